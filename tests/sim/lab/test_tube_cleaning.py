"""tube_cleaning: the scene from a seed, the latched stages, the scripted expert, stable contacts."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("gym_aloha")

from tvfdit.sim import scenes
from tvfdit.sim.aloha import AlohaSim, SimConfig
from tvfdit.sim.expert import ScriptedExpert
from tvfdit.sim.lab import tube_cleaning as tc
from tvfdit.sim.lab.base import GeomSets, body_pose

TASK = "tube_cleaning"
# fixed seeds; the expert succeeds on them with and without approach noise (see the task's report)
SEEDS = (3, 11)


@pytest.fixture(scope="module")
def sim() -> AlohaSim:
    s = AlohaSim(SimConfig(TASK, cameras=()), seed=0)
    yield s
    s.close()


@pytest.fixture(scope="module")
def episodes(sim: AlohaSim) -> dict:
    """One expert episode per seed of SEEDS (the first without noise, the second with the demo's)."""
    out = {}
    for seed, noise in zip(SEEDS, (0.0, 0.05)):
        ep = ScriptedExpert(TASK, approach_noise=noise).episode(seed, sim)
        out[seed] = (ep, sim.task_metrics(), sim.failure_cause())
    return out


def test_spec_and_prompts() -> None:
    spec = scenes.task_spec(TASK)
    assert spec.lab and spec.max_reward == 5
    assert spec.stages[0] == "tube grasped" and spec.stages[-1] == "tube back in the rack"
    assert {"tube_joint", "brush_joint"} <= set(spec.objects)  # the disturbance turns the tube_joint's body
    assert list(spec.checks) == sorted(spec.checks) and spec.checks[-1] < spec.episode_len
    prompts = scenes.lab_task(TASK).prompt_variants()
    assert prompts["concise"] == "brush the tube."
    assert prompts["detailed"] == "take the tube with left hand and scrub with the brush in your right hand."
    assert prompts["irrelevant"] == "this is a test sentence that is not related to the robot's task."


def test_scene_from_a_seed(sim: AlohaSim) -> None:
    a, b, c = (scenes.object_poses(TASK, s) for s in (5, 5, 6))
    assert set(a) == {"tube_joint", "brush_joint", "rack_joint"}
    for joint in a:
        np.testing.assert_array_equal(a[joint], b[joint])
        assert not np.allclose(a[joint][:2], c[joint][:2])  # another seed, another place
    # the tube stands in the rack's hole; the brush lies on the table, clear of the rack
    np.testing.assert_allclose(a["tube_joint"][:2], a["rack_joint"][:2])
    assert a["brush_joint"][0] - tc.TIP > a["rack_joint"][0] + np.sqrt(2) * tc.RACK_HALF

    states = []
    for seed in (5, 5):
        sim.reset(seed)
        for _ in range(25):  # settle, holding the start pose
            sim.act(np.asarray(sim.description.home, dtype=np.float32))
        states.append(sim.physics.data.qpos.copy())
    np.testing.assert_array_equal(states[0], states[1])
    tube, rot = body_pose(sim.physics, "tube")
    assert rot[2, 2] > 0.999 and abs(tube[2] - tc.TUBE_IN_RACK_Z) < 1e-3  # stands still in the rack


def test_no_stage_when_idle(sim: AlohaSim) -> None:
    sim.reset(SEEDS[0])
    home = np.asarray(sim.description.home, dtype=np.float32)
    for _ in range(200):
        sim.act(home)
        assert sim.reward == 0
    assert sim.failure_cause() == "stopped before stage 1 (tube grasped)"
    assert sim.task_metrics()["strokes"] == 0


def test_expert_passes_every_stage_in_order(episodes: dict) -> None:
    for seed, (ep, metrics, cause) in episodes.items():
        assert ep.success and cause is None, f"seed {seed}: stage {ep.max_reward}, {cause}"
        assert ep.actions.shape == (scenes.task_spec(TASK).episode_len, 14)
        assert np.all(np.diff(ep.rewards) >= 0)  # latched
        # each stage is reached once every stage below it holds (both hands lift their objects at
        # once, so stages 1 and 2 may come in one step); scrubbing and the put-back take time
        firsts = [int(np.argmax(ep.rewards >= k)) for k in range(1, 6)]
        assert (
            ep.rewards[0] == 0 and firsts == sorted(firsts) and firsts[1] < firsts[2] < firsts[3] < firsts[4]
        )
        assert metrics["strokes"] >= tc.STROKES and tc.DEEP < metrics["max_depth_cm"] / 100 < tc.TUBE_LEN


def test_random_motion_keeps_contacts_sound(sim: AlohaSim, episodes: dict) -> None:
    """An expert episode's joint targets with smooth random offsets (up to 0.06 rad: the hands
    knock the tube, the rack and the brush about, grasp them off-centre, jam the brush): every state
    finite, no MuJoCo warning, nothing below the table, and no contact of the task's bodies deeper
    than 3 mm (no tunnelling through the tube's walls or the rack)."""
    rng = np.random.default_rng(0)
    ep = episodes[SEEDS[0]][0]
    walk = np.cumsum(rng.normal(0.0, 0.004, ep.actions.shape), axis=0)  # (N, 14)
    offsets = np.clip(walk, -0.06, 0.06)
    offsets[:, [6, 13]] = 0.0  # grippers as commanded
    sim.reset(ep.seed)
    model, data = sim.physics.model, sim.physics.data
    groups = {b: GeomSets.prefixed(model, f"{b}/") for b in ("tube", "brush", "rack")}
    ours = GeomSets(model, {"objects": [g for names in groups.values() for g in names]}).ids["objects"]
    hands = GeomSets(
        model,
        {"hands": [*GeomSets.prefixed(model, "vx300s_left/"), *GeomSets.prefixed(model, "vx300s_right/")]},
    ).ids["hands"]
    touched = 0
    for t, action in enumerate(ep.actions + offsets):
        sim.act(action.astype(np.float32))
        assert np.isfinite(data.qpos).all() and np.isfinite(data.qvel).all()
        n = data.ncon
        for g1, g2, dist in zip(data.contact.geom1[:n], data.contact.geom2[:n], data.contact.dist[:n]):
            if g1 in ours or g2 in ours:
                assert dist > -0.003, f"step {t}: {model.id2name(g1, 'geom')} in {model.id2name(g2, 'geom')}"
                touched += (g1 in hands) or (g2 in hands)
    assert touched > 100  # the hands did handle the objects
    assert int(np.sum(data.warning.number)) == 0
    for body in ("tube", "brush", "rack"):
        assert body_pose(sim.physics, body)[0][2] > -0.005
