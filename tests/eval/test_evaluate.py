"""A short closed-loop evaluation of a random tiny policy: every report field, a video and the plots."""

import json

import numpy as np
import pytest

pytest.importorskip("gym_aloha")

from tvfdit.eval.evaluate import EvalConfig, evaluate
from tvfdit.eval.rollout import Disturbance, RolloutConfig

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def infer():
    from tvfdit.config import get_preset
    from tvfdit.models import TVFDiTPolicy
    from tvfdit.models.inference import InferenceEngine
    from tvfdit.runtime.policy_io import PolicyInference
    from tvfdit.runtime.robot import aloha_description

    policy = TVFDiTPolicy(get_preset("tiny"))
    d = aloha_description()
    policy.set_normalization({"min": np.asarray(d.joint_low), "max": np.asarray(d.joint_high)})
    return PolicyInference(InferenceEngine(policy), seed=0)


def test_two_episode_eval_writes_the_report(infer, tmp_path):
    calls = []

    def counting(model_input):
        calls.append(model_input["tick"])
        return infer(model_input)

    rcfg = RolloutConfig(prompt="transfer the cube", query_every=4, latency_ticks=2, max_steps=24)
    report = evaluate(
        counting, infer.spec, rcfg, EvalConfig(episodes=2, seed=7, videos=1), tmp_path, progress=False
    )
    on_disk = json.loads((tmp_path / "report.json").read_text())
    assert on_disk == json.loads(json.dumps(report))
    for key in ("task", "episodes", "seeds", "successes", "success_rate", "success_rate_wilson95", "reward_stages",
                "prompt", "rollout", "per_episode", "videos", "plots", "wall_seconds"):  # fmt: skip
        assert key in report, key
    assert report["seeds"] == [7, 8] and report["episodes"] == 2
    assert sum(report["reward_stages"].values()) == 2
    lo, hi = report["success_rate_wilson95"]
    assert 0 <= lo <= report["success_rate"] <= hi <= 1
    assert calls == [0, 4, 8, 12, 16, 20] * 2  # a chunk every 4 ticks
    # latency 2: the first two ticks of each episode hold, every other tick comes from a chunk
    assert [e["holds"] for e in report["per_episode"]] == [2, 2]
    assert len(report["videos"]) == 1 and (tmp_path / report["videos"][0]).stat().st_size > 1000
    for plot in report["plots"]:
        assert (tmp_path / plot).read_bytes()[:4] == b"\x89PNG"
    md = (tmp_path / "report.md").read_text()
    assert "Wilson" in md
    # stages by name, and why each episode failed (24 ticks of a random policy solve nothing)
    assert report["stage_names"] == {
        "0": "nothing", "1": "right hand touches the cube", "2": "cube lifted",
        "3": "left hand touches the cube", "4": "handed over",
    }  # fmt: skip
    top = [e["max_reward"] for e in report["per_episode"]]
    assert [e["failure"] for e in report["per_episode"]] == [
        f"stopped before stage {t + 1} ({report['stage_names'][str(t + 1)]})" for t in top
    ]
    assert sum(report["failure_causes"].values()) == 2
    assert "| 4: handed over | 0 |" in md and "failure cause" in md
    assert [e["prompt"] for e in report["per_episode"]] == ["transfer the cube"] * 2


def test_rollout_counts_clamped_and_rate_limited_ticks_apart(infer):
    """Grippers asked to open to 1.5: clipped to 1.0 on every tick, and slowed to 0.1 per tick only
    while they travel from the home opening (0.1) to 1.0."""
    from tvfdit.eval.rollout import rollout
    from tvfdit.runtime.robot import aloha_description
    from tvfdit.sim import make_sim

    home = np.asarray(aloha_description().home, dtype=np.float32)
    target = home.copy()
    target[[6, 13]] = 1.5
    rcfg = RolloutConfig(prompt="transfer the cube", query_every=4, max_steps=20)
    chunk = lambda _: np.tile(target, (infer.spec.chunk_size, 1))  # noqa: E731
    with make_sim(
        "transfer_cube", seed=0, image_size=infer.spec.image_size, cameras=infer.spec.cameras
    ) as sim:
        r = rollout(sim, chunk, infer.spec, rcfg, seed=0)
    assert r.clamped == 20 and r.limited == 20
    assert 8 <= r.rate_limited <= 10  # (1.0 - 0.1) / 0.1 per tick
    assert r.summary()["clamped_ticks"] == 20 and r.summary()["rate_limited_ticks"] == r.rate_limited
    np.testing.assert_allclose(r.actions[-1, [6, 13]], 1.0)


def test_disturbance_moves_the_object(infer, tmp_path):
    from tvfdit.eval.rollout import rollout
    from tvfdit.sim import make_sim

    with make_sim("transfer_cube", seed=3, image_size=infer.spec.image_size) as sim:
        name = sim.object_names[0]
        rcfg = RolloutConfig(
            prompt="x", query_every=8, max_steps=3, disturbance=Disturbance(step=2, offset=(0.1, 0.0, 0.0))
        )
        before = sim.object_pose(name).copy()
        rollout(sim, infer, infer.spec, rcfg, seed=3)
        after = sim.object_pose(name)
        assert after[0] - before[0] == pytest.approx(0.1, abs=0.02)


def test_disturbance_turns_a_free_object_about_the_vertical(infer):
    """The cube on the table, in no hand: it turns in place about the vertical through its centre."""
    from tvfdit.sim import make_sim

    with make_sim("transfer_cube", seed=3, image_size=infer.spec.image_size, cameras=()) as sim:
        name = sim.object_names[0]
        before = sim.object_pose(name)
        assert sim.rotate_object(name, 30.0) == "vertical"
        after = sim.object_pose(name)
    np.testing.assert_allclose(after[:3], before[:3], atol=1e-12)
    # the sampler places the cube unrotated: now a 30-degree turn about z
    half = np.deg2rad(30.0) / 2
    np.testing.assert_allclose(after[3:], [np.cos(half), 0, 0, np.sin(half)], atol=1e-9)


def test_eval_prompt_variant_gives_each_episode_the_tasks_prompt(infer, tmp_path):
    from tvfdit.sim.prompts import IRRELEVANT

    rcfg = RolloutConfig(prompt="unused", query_every=8, max_steps=2)
    cfg = EvalConfig(episodes=1, seed=7, videos=0, prompt_variant="irrelevant")
    report = evaluate(infer, infer.spec, rcfg, cfg, tmp_path, progress=False)
    assert report["per_episode"][0]["prompt"] == IRRELEVANT
    assert report["prompt"] is None and report["prompt_variant"] == "irrelevant"
    assert "irrelevant prompt of each episode" in (tmp_path / "report.md").read_text()
    with pytest.raises(Exception, match="prompt_variant='vague'"):
        EvalConfig(prompt_variant="vague")


def test_rollout_feeds_the_measured_joints_to_a_state_token_policy(infer):
    import dataclasses

    from tvfdit.eval.rollout import rollout
    from tvfdit.sim import make_sim

    spec = dataclasses.replace(infer.spec, state_dim=14)
    seen = []

    def fake(model_input):
        seen.append(model_input["state"].copy())
        return np.repeat(model_input["state"][None], spec.chunk_size, axis=0)  # hold the current pose

    with make_sim("transfer_cube", seed=5, image_size=spec.image_size) as sim:
        r = rollout(sim, fake, spec, RolloutConfig(prompt="x", query_every=2, max_steps=5), seed=5)
    assert len(seen) == 3 and all(s.dtype == np.float32 and s.shape == (14,) for s in seen)
    np.testing.assert_allclose(seen[0], r.qpos[0], atol=1e-6)  # tick 0: the reset pose
    np.testing.assert_allclose(seen[1], r.qpos[2], atol=1e-6)
