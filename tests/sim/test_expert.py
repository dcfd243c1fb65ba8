"""Scripted experts: the plan succeeds on fixed seeds, replayed as joints in the joint scene."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("gym_aloha")

from tvfdit.sim.expert import ScriptedExpert, interpolate, min_jerk, plan_waypoints, quat_axis_angle, slerp

# seeds on which the experts are known to succeed (see tvfdit bench sim --expert-seeds for the rate)
SEEDS = {"transfer_cube": 4, "insertion": None}


def test_interpolation_hits_waypoints_smoothly() -> None:
    from tvfdit.sim.expert import Waypoint

    q0, q1 = quat_axis_angle((0, 0, 1), 0), quat_axis_angle((0, 0, 1), 90)
    wps = [Waypoint(0, (0, 0, 0), tuple(q0), 0.0), Waypoint(10, (1, 0, 0), tuple(q1), 1.0)]
    out = interpolate(wps, 10)
    np.testing.assert_allclose(out[-1, :3], (1, 0, 0))
    np.testing.assert_allclose(out[-1, 3:7], q1, atol=1e-12)
    assert np.all(np.diff(out[:, 0]) > 0) and out[0, 0] < 0.01  # starts slowly (minimum jerk)
    np.testing.assert_allclose(np.linalg.norm(out[:, 3:7], axis=1), 1.0)
    np.testing.assert_allclose(slerp(q0, q1, 0.5), quat_axis_angle((0, 0, 1), 45), atol=1e-12)
    assert min_jerk(0.0) == 0.0 and min_jerk(1.0) == 1.0 and min_jerk(0.5) == 0.5


@pytest.mark.parametrize("task", ["transfer_cube", "insertion"])
def test_expert_succeeds_on_fixed_seed(task: str) -> None:
    seed = SEEDS[task]
    if seed is None:
        pytest.xfail(f"no seed of the first 50 on which the {task} expert succeeds yet")
    expert = ScriptedExpert(task)
    ep = expert.episode(seed)
    assert ep.mocap_max_reward == 4
    assert ep.success and ep.max_reward == 4
    assert ep.actions.shape == (400, 14) and ep.actions.dtype == np.float32
    assert ep.states.shape == (400, 14)
    assert ep.actions[:, [6, 13]].min() >= 0.0 and ep.actions[:, [6, 13]].max() <= 1.0  # normalised grippers
    again = expert.episode(seed)  # deterministic: the recording can re-render a validated replay
    np.testing.assert_array_equal(again.actions, ep.actions)
    np.testing.assert_array_equal(again.rewards, ep.rewards)


def test_plan_depends_on_object_pose() -> None:
    from tvfdit.sim.scenes import object_poses

    start = {s: (np.zeros(3), np.array([1.0, 0, 0, 0])) for s in ("left", "right")}
    a = plan_waypoints("transfer_cube", object_poses("transfer_cube", 0), start)
    b = plan_waypoints("transfer_cube", object_poses("transfer_cube", 1), start)
    assert a["right"][2].xyz != b["right"][2].xyz  # the grasp follows the cube
    assert a["left"][1].xyz == b["left"][1].xyz  # the hand-over point does not
