"""tube_arrangement (the paper's Task 2) and tube_arrangement_hole: scene, stages, knock, prompts, expert."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

pytest.importorskip("gym_aloha")

from tvfdit.sim import scenes
from tvfdit.sim.aloha import AlohaSim, SimConfig
from tvfdit.sim.expert import ScriptedExpert
from tvfdit.sim.lab import tube_arrangement as ta
from tvfdit.sim.prompts import IRRELEVANT, prompt_variants

TASK = "tube_arrangement"
HOLE_TASK = "tube_arrangement_hole"
TUBES = tuple(f"tube{i}_joint" for i in range(ta.N_TUBES))


@pytest.fixture(scope="module")
def sim() -> AlohaSim:
    s = AlohaSim(SimConfig(TASK, cameras=()), seed=0)
    yield s
    s.close()


@pytest.fixture(scope="module")
def episode(sim: AlohaSim):
    """One scripted demonstration with the demo's approach noise (seed 3), replayed in ``sim``."""
    return ScriptedExpert(TASK, approach_noise=0.05).episode(3, sim)


def _state(sim: AlohaSim) -> np.ndarray:
    return sim.physics.data.qpos.copy()


def test_scene_from_seed_is_reproducible(sim: AlohaSim) -> None:
    sim.reset(5)
    a = _state(sim)
    sim.reset(6)
    b = _state(sim)
    sim.reset(5)
    np.testing.assert_array_equal(_state(sim), a)
    assert not np.allclose(a, b)
    again = scenes.object_poses(TASK, 5)
    for joint, pose in scenes.object_poses(TASK, 5).items():
        np.testing.assert_array_equal(pose, again[joint])


def test_tubes_lie_apart_in_the_tray() -> None:
    for seed in range(30):
        poses = ta.TASK.sample_poses(seed)
        ends = []
        for j in TUBES:
            p = poses[j]
            axis = ta.tube_axis(p[3:])
            on_side = abs(axis[2]) < 1e-9 and p[2] == pytest.approx(ta.TRAY_FLOOR + ta.TUBE_RADIUS)
            assert on_side
            assert axis[0] < -np.cos(ta.YAW_SPREAD) + 1e-9  # cap towards the left arm
            for end in (p[:2] + ta.HALF * axis[:2], p[:2] - ta.HALF * axis[:2]):
                assert ta.TRAY_X[0] + ta.TUBE_RADIUS < end[0] < ta.TRAY_X[1] - ta.TUBE_RADIUS
                assert ta.TRAY_Y[0] + ta.TUBE_RADIUS < end[1] < ta.TRAY_Y[1] - ta.TUBE_RADIUS
            ends.append((p[:2] - ta.HALF * axis[:2], p[:2] + ta.HALF * axis[:2]))
        for i in range(len(ends)):
            for k in range(i):
                assert ta._segment_distance(*ends[i], *ends[k]) > 2 * ta.TUBE_RADIUS + ta.MIN_GAP


def test_both_variants_share_the_tubes_and_differ_in_the_hole() -> None:
    holes = []
    for seed in range(20):
        base, hole = ta.TASK.sample_poses(seed), ta.TASK_HOLE.sample_poses(seed)
        for j in TUBES:
            np.testing.assert_array_equal(base[j], hole[j])
        assert ta.TASK.target_hole(seed) == ta.FIXED_HOLE
        holes.append(ta.TASK_HOLE.target_hole(seed))
        np.testing.assert_allclose(hole["hole_marker_joint"][:2], ta.HOLES[holes[-1]])
    assert set(holes) == set(range(ta.N_HOLES))


def test_prompts() -> None:
    assert prompt_variants(TASK) == {
        "irrelevant": IRRELEVANT,
        "concise": "set the tube.",
        "detailed": (
            "pick up the tube placed in the box with right hand, receive it with left hand, "
            "and place it in the tube rack."
        ),
    }
    assert prompt_variants(TASK, 4) == prompt_variants(TASK)
    general = prompt_variants(HOLE_TASK)
    assert general["irrelevant"] == IRRELEVANT and "designated hole" in general["concise"]
    for seed in range(10):
        word = ta.ORDINALS[ta.TASK_HOLE.target_hole(seed)]
        p = prompt_variants(HOLE_TASK, seed)
        assert p["concise"] == f"set the tube in the {word} hole."
        assert p["detailed"] == (
            "pick up the tube placed in the box with right hand, receive it with left hand, "
            f"and place it in the {word} hole of the tube rack."
        )
        assert p["irrelevant"] == IRRELEVANT


def test_progress_reads_the_episode_hole() -> None:
    sim = AlohaSim(SimConfig(HOLE_TASK, cameras=()), seed=0)
    try:
        for seed in range(6):
            sim.reset(seed)
            assert sim.env.task.progress.hole_index == ta.TASK_HOLE.target_hole(seed)
    finally:
        sim.close()


def test_no_stage_when_holding_still(sim: AlohaSim) -> None:
    sim.reset(2)
    home = np.asarray(sim.description.home, dtype=np.float64)
    for _ in range(100):
        sim.act(home)
        assert sim.reward == 0
    assert sim.failure_cause() == "stopped before stage 1 (target grasped)"
    assert sim.task_metrics() == {"others_max_displacement_cm": pytest.approx(0, abs=0.1), "knocked_tubes": 0}


def test_expert_passes_every_stage_in_order(episode) -> None:
    r = episode.rewards
    assert episode.success and episode.mocap_max_reward == 4
    assert np.all(np.diff(r) >= 0)  # latched
    firsts = [int(np.argmax(r >= k)) for k in range(1, 5)]
    assert all(r[f] == k for f, k in zip(firsts, range(1, 5)))  # each stage seen on its own
    assert firsts == sorted(firsts) and firsts[0] > 0


@pytest.mark.parametrize(("task", "seed"), [(TASK, 11), (HOLE_TASK, 6)])
def test_expert_succeeds(task: str, seed: int) -> None:
    if task == HOLE_TASK:
        assert ta.TASK_HOLE.target_hole(seed) != ta.FIXED_HOLE  # a hole the base task never uses
    expert = ScriptedExpert(task, approach_noise=0.05)
    ep = expert.episode(seed)
    assert ep.success, ep.rewards.max()


def test_a_knock_is_the_failure_cause_and_prevents_success(sim: AlohaSim, episode) -> None:
    sim.reset(episode.seed)
    other = sim.object_pose("tube2_joint")
    sim.set_object_pose("tube2_joint", other + np.r_[0.0, 0.0, 0.031, 0, 0, 0, 0])  # lifted 3.1 cm
    for a in episode.actions:
        sim.act(a)
    assert not sim.success and sim.max_reward == 3
    assert sim.failure_cause() == "knocked another tube (moved over 2 cm)"  # how far: the metrics
    m = sim.task_metrics()
    assert m["knocked_tubes"] >= 1 and m["others_max_displacement_cm"] > 2


def _assert_physical(sim: AlohaSim, where: object) -> None:
    """No tube's axis inside a wall box of the tray or the rack (tunnelled) or under the table, all finite."""
    model, data = sim.physics.model, sim.physics.data
    box = int(mujoco.mjtGeom.mjGEOM_BOX)
    names = [model.id2name(g, "geom") or "" for g in range(model.ngeom)]
    walls = [g for g, n in enumerate(names) if n.startswith(("tray/", "rack/")) and model.geom_type[g] == box]
    along = np.linspace(-ta.HALF + ta.TUBE_RADIUS, ta.HALF - ta.TUBE_RADIUS, 15)[:, None]  # the axis, inside
    assert np.isfinite(data.qpos).all() and np.isfinite(data.qvel).all(), where
    for j in TUBES:
        pose = sim.object_pose(j)
        pts = pose[:3] + along * ta.tube_axis(pose[3:])
        assert pts[:, 2].min() > 0.5 * ta.TUBE_RADIUS, (where, j)  # not through the table
        for g in walls:
            local = (pts - data.geom_xpos[g]) @ data.geom_xmat[g].reshape(3, 3)
            inside = np.all(np.abs(local) < model.geom_size[g] - 0.001, axis=1)
            assert not inside.any(), (where, j, names[g])
    assert int(data.warning.number.sum()) == 0, where


def test_long_random_run_stays_physical(sim: AlohaSim, episode) -> None:
    """The demonstration with a slow random wobble of every arm joint (up to 0.25 rad): the hands
    sweep through the tray (seed 8: a tube is swept over the wall onto the table)."""
    rng = np.random.default_rng(0)
    n = len(episode.actions)
    knots = rng.uniform(-0.25, 0.25, size=(n // 50 + 2, 14))
    steps = np.arange(n) / 50
    wobble = np.stack([np.interp(steps, np.arange(len(knots)), knots[:, j]) for j in range(14)], axis=1)
    wobble[:, [6, 13]] = 0.0  # the grippers as demonstrated
    for seed in (episode.seed, 8):
        sim.reset(seed)
        for t in range(n):
            sim.act(episode.actions[t] + wobble[t])
            if t % 10 == 0 or t == n - 1:
                _assert_physical(sim, (seed, t))


def test_tubes_dropped_on_the_rack_stay_out_of_its_walls(sim: AlohaSim) -> None:
    """The target dropped from 6 cm onto each socket's rim, tilted, and a tube dropped across the
    sockets: the 3 mm walls hold."""
    home = np.asarray(sim.description.home, dtype=np.float64)
    tilt = np.r_[np.cos(np.deg2rad(10)), np.sin(np.deg2rad(10)), 0.0, 0.0]  # 20 degrees about x
    for i, hole in enumerate(ta.HOLES):
        sim.reset(i)
        rim = hole + np.array([0.009, 0.0])
        sim.set_object_pose("tube0_joint", np.r_[rim, ta.RACK_TOP + ta.HALF + 0.06, tilt])
        row = ta.RACK_CENTRE + np.array([0.01 * i, 0.0])
        across = np.r_[row, ta.RACK_TOP + 0.05, np.cos(np.pi / 4), 0, np.sin(np.pi / 4), 0]
        sim.set_object_pose("tube1_joint", across)  # lying along x above the row
        for t in range(60):
            sim.act(home)
            _assert_physical(sim, (i, t))


def test_a_tube_in_another_hole_is_the_failure_cause(sim: AlohaSim) -> None:
    sim.reset(1)
    hole = ta.HOLES[0]
    sim.set_object_pose("tube0_joint", np.r_[hole, ta.RACK_PLATE + ta.HALF + 0.002, 1.0, 0, 0, 0])  # upright
    home = np.asarray(sim.description.home, dtype=np.float64)
    for _ in range(10):
        sim.act(home)
    assert sim.max_reward == 0
    assert sim.failure_cause() == "put the tube in the first hole, not the third"
