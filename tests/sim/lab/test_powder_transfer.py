"""powder_transfer (the paper's Task 3): seeded scene, stages, the scripted expert, stable physics."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("gym_aloha")

from tvfdit.sim import scenes
from tvfdit.sim.aloha import AlohaSim, SimConfig
from tvfdit.sim.expert import ScriptedExpert
from tvfdit.sim.lab import powder_transfer as pt
from tvfdit.sim.waypoints import rotate

TASK = "powder_transfer"
SEEDS = (1, 4)  # the expert succeeds on both (and on most seeds: see the task's report)


@pytest.fixture(scope="module")
def sim() -> AlohaSim:
    s = AlohaSim(SimConfig(TASK, cameras=()))
    yield s
    s.close()


def _granules(sim: AlohaSim) -> np.ndarray:
    """(N, 3) granule centres."""
    model = sim.physics.model
    ids = [model.name2id(f"granule_{i}", "body") for i in range(pt.N_GRANULES)]
    return sim.physics.data.xpos[ids].copy()


def test_seed_fixes_the_scene(sim: AlohaSim) -> None:
    a, b, c = (pt.TASK.sample_poses(s) for s in (5, 5, 6))
    assert a.keys() == b.keys() and len(a) == 4 + pt.N_GRANULES
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    assert not np.allclose(a["tube_joint"], c["tube_joint"]) and not np.allclose(
        a["spoon_joint"], c["spoon_joint"]
    )
    sim.reset(5)
    first = sim.physics.data.qpos.copy()
    sim.reset(5)
    np.testing.assert_array_equal(sim.physics.data.qpos, first)
    # the granules start at rest inside the bowl, below its rim
    local = _granules(sim) - sim.physics.named.data.xpos["powder_bowl"]
    assert np.all(np.abs(local[:, 0]) < pt.BOWL_IN[0]) and np.all(np.abs(local[:, 1]) < pt.BOWL_IN[1])
    assert np.all(local[:, 2] > pt.BOWL_FLOOR) and np.all(local[:, 2] < pt.BOWL_HEIGHT)
    assert scenes.task_spec(TASK).objects == ("tube_joint", "spoon_joint")
    assert pt.TASK.prompts["concise"] == "put powder into a tube."


def test_the_spoons_handle_points_at_the_right_shoulder() -> None:
    """The handle points from its grasp point at the right arm's waist axis within the seeded
    +-YAW_NOISE degrees: the right hand grasps it in the arm's vertical plane."""
    off = []
    for seed in range(30):
        spoon = pt.TASK.sample_poses(seed)["spoon_joint"]
        heading = rotate(spoon[3:], np.array([1.0, 0, 0]))
        assert abs(heading[2]) < 1e-9  # lying flat: a turn about z only
        grasp = spoon[:2] + np.array([pt.SPOON_GRASP[0], 0.0])  # the yaw's reference point
        to_shoulder = np.asarray(pt.RIGHT_SHOULDER) - grasp
        bearing = np.degrees(np.arctan2(to_shoulder[1], to_shoulder[0]))
        off.append(np.degrees(np.arctan2(heading[1], heading[0])) - bearing)
    assert np.all(np.abs(off) <= pt.YAW_NOISE + 1e-6) and np.std(off) > 1.0, off


def test_granules_slide_without_turning(sim: AlohaSim) -> None:
    """Each granule has three slide joints (no rotation): its 3-D start position goes through
    ``set_object_poses`` to exactly those joints, and it never turns."""
    model = sim.physics.model
    for i in range(pt.N_GRANULES):
        b = model.name2id(f"granule_{i}", "body")
        assert model.body_dofnum[b] == 3 and model.body_jntnum[b] == 3
        j = model.body_jntadr[b]
        assert list(model.jnt_type[j : j + 3]) == [2, 2, 2]  # mjJNT_SLIDE
    poses = pt.TASK.sample_poses(3)
    sim.reset(3)
    np.testing.assert_array_equal(_granules(sim), [poses[f"granule_{i}_joint"] for i in range(pt.N_GRANULES)])
    # a short pose zeroes only its own joints' velocities
    vadr = [model.jnt_dofadr[model.name2id(f"granule_{i}_joint", "joint")] for i in (0, 1)]
    sim.physics.data.qvel[vadr[0] : vadr[0] + 6] = 1.0
    scenes.set_object_poses(sim.physics, {"granule_0_joint": poses["granule_0_joint"]})
    np.testing.assert_array_equal(sim.physics.data.qvel[vadr[0] : vadr[0] + 3], 0.0)
    np.testing.assert_array_equal(sim.physics.data.qvel[vadr[1] : vadr[1] + 3], 1.0)
    sim.reset(3)
    home = np.asarray(sim.description.home, dtype=np.float32)
    for _ in range(10):
        sim.act(home)
    quats = sim.physics.data.xquat[[model.name2id(f"granule_{i}", "body") for i in range(pt.N_GRANULES)]]
    np.testing.assert_array_equal(quats, np.tile([1.0, 0, 0, 0], (pt.N_GRANULES, 1)))


def test_the_turn_tip_up_clears_the_bowl_floor() -> None:
    """While the spoon turns tip up in the bowl, the dish's back bottom edge stays 1 mm or more
    above the bowl's floor (it dug in and flung the granules out), exactly 1 mm once it binds."""
    back = np.array([pt.DISH_IN[0] + pt.DISH_WALL, 0.0, -pt.DISH_FLOOR])  # in the spoon's frame

    def edge_z(tip_z: float, tilt: float) -> float:
        p, q = pt._spoon_at(np.array([0.0, 0.0, tip_z]), tilt)
        return float((p + rotate(q, back))[2])

    assert edge_z(pt._tip_clear(-8.0), -8.0) == pytest.approx(pt.BOWL_FLOOR + 0.001, abs=1e-9)
    # by hand: 4 mm floor + 1 mm + the floor plate's 2 mm + the 38.5 mm dish's rise at 8 degrees
    assert pt._tip_clear(-8.0) == pytest.approx(
        0.005 + 0.002 * np.cos(np.radians(8)) + 0.0385 * np.sin(np.radians(8))
    )
    assert pt._tip_clear(pt.SCOOP_TILT) == pytest.approx(pt.BOWL_FLOOR + 0.0015)  # tip down: its own floor
    turning = [
        (off, tilt) for t, base, off, tilt in pt._spoon_path() if base == "bowl" and off[2] < pt.BOWL_HEIGHT
    ]
    assert any(tilt <= 0 for _, tilt in turning)
    for off, tilt in turning:
        assert edge_z(off[2], tilt) >= pt.BOWL_FLOOR + 0.001 - 1e-9, (off, tilt)


def test_doing_nothing_reaches_no_stage(sim: AlohaSim) -> None:
    sim.reset(2)
    home = np.asarray(sim.description.home, dtype=np.float32)
    for _ in range(100):
        sim.act(home)
    assert sim.max_reward == 0
    assert sim.task_metrics() == {"scooped": 0, "in_tube": 0, "transferred_fraction": 0.0}
    assert sim.failure_cause() == "stopped before stage 1 (tube held)"


@pytest.mark.parametrize("seed", SEEDS)
def test_expert_passes_every_stage_and_pours(sim: AlohaSim, seed: int) -> None:
    ep = ScriptedExpert(TASK).episode(seed, sim)
    assert ep.success, f"seed {seed}: stage {ep.max_reward}, {sim.failure_cause()}"
    assert ep.actions.shape == (pt.EPISODE_LEN, 14)
    stages = ep.rewards
    assert np.all(np.diff(stages) >= 0)  # latched
    # every stage in order (both grasps may be first seen on the same step); the scoop, the carry
    # and the pour each after the one before
    first = [int(np.argmax(stages >= s)) for s in range(1, 6)]
    assert stages[0] == 0 and stages[-1] == 5 and first == sorted(first)
    assert first[1] < first[2] < first[3] < first[4], first
    m = sim.task_metrics()
    assert m["scooped"] >= pt.MIN_SCOOPED and m["in_tube"] >= pt.POURED_FRACTION * m["scooped"]
    assert m["transferred_fraction"] == m["in_tube"] / m["scooped"]
    assert sim.failure_cause() is None


def test_random_arm_motion_keeps_the_physics_sound(sim: AlohaSim) -> None:
    """Smooth random joint targets around the start pose, sweeping through the objects' space:
    nothing leaves the table, falls through it or sinks into a wall, and MuJoCo warns of nothing."""
    sim.reset(9)
    rng = np.random.default_rng(0)
    home = np.asarray(sim.description.home, dtype=np.float64)
    target, goal = home.copy(), home.copy()
    for t in range(300):
        if t % 40 == 0:
            goal = home + np.r_[rng.uniform(-0.6, 0.6, 6), 0, rng.uniform(-0.6, 0.6, 6), 0]
            goal[[1, 8]] = home[[1, 8]] + rng.uniform(0.0, 0.9, 2)  # shoulders forward, to the table
            goal[[6, 13]] = rng.uniform(0, 1, 2)
        target += 0.1 * (goal - target)
        sim.act(target.astype(np.float32))
    data = sim.physics.data
    assert np.isfinite(data.qpos).all() and np.isfinite(data.qvel).all()
    assert not data.warning.number.any(), data.warning.number
    for body in ("tube", "spoon", "powder_bowl", "tube_holder"):
        assert sim.physics.named.data.xpos[body][2] > -0.005, body
    g = _granules(sim)
    assert np.all(g[:, 2] > pt.GRANULE_R - 0.002)  # on the table or above, never through it
    # none inside the bowl's walls: inside the inner box, or outside the outer one (or above it)
    local = np.abs(g - sim.physics.named.data.xpos["powder_bowl"])
    inner = (local[:, 0] < pt.BOWL_IN[0]) & (local[:, 1] < pt.BOWL_IN[1])
    outer = (local[:, 0] > pt.BOWL_IN[0] + pt.BOWL_WALL) | (local[:, 1] > pt.BOWL_IN[1] + pt.BOWL_WALL)
    assert np.all(inner | outer | (g[:, 2] > pt.BOWL_HEIGHT))


def test_failure_causes_are_categories_and_the_counts_metrics(sim: AlohaSim) -> None:
    """Causes aggregate in the reports' histogram (no counts in them); the counts are the metrics."""
    sim.reset(2)
    progress = sim.env.task.progress
    progress.stage, progress.scooped, progress.in_tube = 4, 10, 2
    assert progress.failure() == "spilled (under 50% reached the tube)"
    assert progress.metrics() == {"scooped": 10, "in_tube": 2, "transferred_fraction": 0.2}
    progress.stage, progress.scooped, progress.in_tube = 2, 3, 0
    assert progress.failure() == "too few scooped (under 4)"
    progress.scooped = 0
    assert progress.failure() == "nothing scooped"
