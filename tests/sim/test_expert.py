"""Scripted experts: the plan succeeds on fixed seeds, replayed as joints in the joint scene."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("gym_aloha")

from tvfdit.sim import scenes
from tvfdit.sim.expert import (
    PUSHED,
    ScriptedExpert,
    interpolate_waypoints,
    min_jerk,
    plan_waypoints,
    quat_axis_angle,
    quat_mul,
    slerp,
)

# fixed seeds; both experts succeed on 50 of seeds 0..49 (tvfdit bench sim --expert-seeds 50)
SEEDS = (0, 7, 31)


def test_interpolation_hits_waypoints_smoothly() -> None:
    from tvfdit.sim.expert import Waypoint

    q0, q1 = quat_axis_angle((0, 0, 1), 0), quat_axis_angle((0, 0, 1), 90)
    wps = [Waypoint(0, (0, 0, 0), tuple(q0), 0.0), Waypoint(10, (1, 0, 0), tuple(q1), 1.0)]
    out = interpolate_waypoints(wps, 10)
    np.testing.assert_allclose(out[-1, :3], (1, 0, 0))
    np.testing.assert_allclose(out[-1, 3:7], q1, atol=1e-12)
    assert np.all(np.diff(out[:, 0]) > 0) and out[0, 0] < 0.01  # starts slowly (minimum jerk)
    np.testing.assert_allclose(np.linalg.norm(out[:, 3:7], axis=1), 1.0)
    np.testing.assert_allclose(slerp(q0, q1, 0.5), quat_axis_angle((0, 0, 1), 45), atol=1e-12)
    assert min_jerk(0.0) == 0.0 and min_jerk(1.0) == 1.0 and min_jerk(0.5) == 0.5


@pytest.mark.parametrize("task", ["transfer_cube", "insertion"])
def test_expert_succeeds_on_fixed_seeds(task: str) -> None:
    expert = ScriptedExpert(task)
    for seed in SEEDS:
        ep = expert.episode(seed)
        assert ep.success and ep.max_reward == 4, f"{task} seed {seed}: replay reached stage {ep.max_reward}"
    assert ep.actions.shape == (400, 14) and ep.actions.dtype == np.float32
    assert ep.states.shape == (400, 14)
    assert ep.actions[:, [6, 13]].min() >= 0.0 and ep.actions[:, [6, 13]].max() <= 1.0  # normalised grippers
    again = expert.episode(seed)  # deterministic: the recording can re-render a validated replay
    np.testing.assert_array_equal(again.actions, ep.actions)
    np.testing.assert_array_equal(again.rewards, ep.rewards)


@pytest.mark.parametrize("task", ["transfer_cube", "insertion"])
def test_wrist_keeps_one_joint_solution(task: str) -> None:
    """Seed 11 passes the wrist singularity on the flipped branch (forearm roll ~ +-pi, wrist
    rotation ~ -+pi) without the forearm-roll spring; with it, every demonstration stays on the
    roll ~ 0 branch, so the same hand motion is always the same joint trajectory."""
    expert = ScriptedExpert(task)
    roll = [3, 10]  # left, right forearm roll in the 14-D vector
    assert np.abs(expert.joint_trajectory(11)[0][:, roll]).max() < 1.5
    scenes.spring_forearm_rolls(expert._mocap.physics, stiffness=0.0)  # the same scene without it
    assert np.abs(expert.joint_trajectory(11)[0][:, roll]).max() > 2.5


def test_mocap_welds_hold_the_grippers_close() -> None:
    """With the XML's soft welds the grippers trail their mocap targets by 5-12 cm."""
    env = scenes.make_environment("transfer_cube", mocap=True)
    env.task.poses = scenes.object_poses("transfer_cube", 0)
    env.reset()
    physics, offsets = env.physics, scenes.weld_offsets(env.physics.model)
    target = [
        np.concatenate([physics.data.mocap_pos[i], physics.data.mocap_quat[i], [0.0]]) for i in range(2)
    ]
    target[1][:3] += (-0.08, 0.05, -0.1)  # the right hand forwards, down and in
    for _ in range(50):
        env.step(np.concatenate(target))
    for i, side in enumerate(scenes.HANDS):
        pos, _ = scenes.hand_pose(physics, side, offsets[side])
        assert np.linalg.norm(pos - target[i][:3]) < 0.01, side


def test_insertion_aims_the_peg_at_where_the_socket_is() -> None:
    """Seen at the checkpoint: socket 2 cm off its planned place, turned 5 degrees about z; the
    right hand holds the peg's centre 1 cm below its grasp point. The push must end with the peg's
    centre ``PUSHED`` along the socket's axis."""
    poses = scenes.object_poses("insertion", 0)
    start = {s: (np.zeros(3), np.array([1.0, 0, 0, 0])) for s in scenes.HANDS}
    planned = plan_waypoints("insertion", poses, start)
    socket, yaw = np.array([-0.1, 0.52, 0.16]), quat_axis_angle((0, 0, 1), 5)
    hand = np.array(planned["right"][5].xyz)  # where the plan holds the right hand at the check
    peg = hand + np.array([0, 0, -0.01])
    level = np.array([1.0, 0, 0, 0])
    seen = {
        "blue_socket_joint": np.concatenate([socket, yaw]),
        "red_peg_joint": np.concatenate([peg, level]),
        "right": np.concatenate([hand, level]),
        "left": np.concatenate([planned["left"][-1].xyz, level]),
    }
    aimed = plan_waypoints("insertion", poses, start, seen)
    assert [w.xyz for w in aimed["right"][:6]] == [w.xyz for w in planned["right"][:6]]  # the past stays
    push = aimed["right"][-1]
    axis = np.array([np.cos(np.deg2rad(5)), np.sin(np.deg2rad(5)), 0.0])
    turned_offset = np.array([0, 0, -0.01])  # a turn about z leaves a vertical offset as it is
    np.testing.assert_allclose(np.array(push.xyz) + turned_offset, socket + PUSHED * axis, atol=1e-9)
    np.testing.assert_allclose(
        np.abs(np.dot(push.quat, quat_mul(yaw, planned["right"][-1].quat))), 1.0, atol=1e-9
    )


def test_plan_depends_on_object_pose() -> None:
    from tvfdit.sim.scenes import object_poses

    start = {s: (np.zeros(3), np.array([1.0, 0, 0, 0])) for s in ("left", "right")}
    a = plan_waypoints("transfer_cube", object_poses("transfer_cube", 0), start)
    b = plan_waypoints("transfer_cube", object_poses("transfer_cube", 1), start)
    assert a["right"][2].xyz != b["right"][2].xyz  # the grasp follows the cube
    assert a["left"][1].xyz == b["left"][1].xyz  # the hand-over point does not


def test_approach_noise_moves_only_the_first_waypoint_above_the_object() -> None:
    from tvfdit.sim.scenes import object_poses

    start = {s: (np.zeros(3), np.array([1.0, 0, 0, 0])) for s in ("left", "right")}
    poses = object_poses("transfer_cube", 3)
    noisy = ScriptedExpert("transfer_cube", approach_noise=0.05)
    off = noisy.approach_offsets(3)
    assert all(np.linalg.norm(v) <= 0.05 and v[2] == 0.0 for v in off.values())
    assert np.linalg.norm(off["right"]) > 0 and np.array_equal(
        off["right"], noisy.approach_offsets(3)["right"]
    )
    assert not np.array_equal(off["right"], noisy.approach_offsets(4)["right"])  # each seed its own
    assert all(not v.any() for v in ScriptedExpert("transfer_cube").approach_offsets(3).values())
    a = plan_waypoints("transfer_cube", poses, start)
    b = plan_waypoints("transfer_cube", poses, start, approach=off)
    np.testing.assert_allclose(np.subtract(b["right"][1].xyz, a["right"][1].xyz), off["right"])
    assert [w.xyz for w in b["right"][2:]] == [w.xyz for w in a["right"][2:]]  # the grasp is unchanged
    with pytest.raises(ValueError, match="approach_noise"):
        ScriptedExpert("transfer_cube", approach_noise=-0.01)


@pytest.mark.slow
@pytest.mark.parametrize("task", ["transfer_cube", "insertion"])
def test_expert_with_approach_noise_still_succeeds(task: str) -> None:
    ep = ScriptedExpert(task, approach_noise=0.05).episode(SEEDS[0])
    assert ep.success, (task, ep.max_reward)
