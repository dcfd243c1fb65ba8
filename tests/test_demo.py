"""`tvfdit demo` end to end at a tiny budget: record -> cache -> train -> eval -> report."""

import json

import pytest

pytest.importorskip("gym_aloha")
pytestmark = pytest.mark.slow


def test_demo_end_to_end_tiny_budget(tmp_path, capsys):
    from tvfdit.cli import main

    out = tmp_path / "demo"
    args = ["demo", "--out", str(out), "--episodes", "2", "--steps", "4", "--batch-size", "4",
            "--eval-episodes", "1", "--eval-max-steps", "8", "--videos", "1", "--no-progress",
            "--state-dim", "14", "--no-compile", "--chunk-size", "12", "--readout-tokens", "2",
            "--action-patch", "2"]  # fmt: skip
    assert main(args) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["encoder_weights"] == "random" and "random" in report["encoder_weights_note"]
    assert report["dataset"]["episodes"] == 2
    tried = report["dataset"]["expert_seeds_tried"]  # seeds whose expert failed are tried and dropped
    assert tried >= 2 and report["dataset"]["expert_success_rate"] == pytest.approx(2 / tried)
    assert report["training"]["steps"] == 4 and report["training"]["val_loss"] is not None
    assert report["evaluation"]["episodes"] == 1
    assert set(report["stage_seconds"]) == {"record demonstrations", "feature cache", "train", "evaluate"}
    assert (out / "train" / "policy" / "model.safetensors").is_file()
    assert report["training"]["state_dim"] == 14  # the state token path: stats, training, rollout input
    policy_meta = json.loads((out / "train" / "policy" / "config.json").read_text())["policy"]
    assert policy_meta["state_dim"] == 14
    # --chunk-size reaches the policy
    assert report["training"]["chunk_size"] == policy_meta["chunk_size"] == 12
    # the read-out tokens reach the adapter: trained, saved, and run by the runtime's engine in eval
    assert report["training"]["readout_tokens"] == policy_meta["adapter"]["readout_tokens"] == 2
    # --action-patch reaches the expert: 6 tokens of 2 actions each, trained, saved and evaluated
    assert report["training"]["action_patch"] == policy_meta["expert"]["action_patch"] == 2
    assert "state" in json.loads((out / "train" / "policy" / "normalization.json").read_text())
    # the top camera's narrower view is recorded, travels with the checkpoint and is evaluated with
    info = json.loads((out / "dataset" / "meta" / "info.json").read_text())
    assert info["tvfdit"]["record_config"]["fovy"] == [["top", 45.0]]
    ckpt_meta = json.loads((out / "train" / "policy" / "config.json").read_text())
    assert ckpt_meta["recorded_with"]["fovy"] == [["top", 45.0]]
    assert ckpt_meta["trained_prompts"] == [report["prompt"]]  # the detailed prompt: eval's default
    assert json.loads((out / "eval" / "report.json").read_text())["camera_fovy"] == {"top": 45.0}
    assert (out / "eval" / "report.json").is_file() and (out / "eval" / "joint_trajectories.png").is_file()
    assert (out / "eval" / report["evaluation"]["videos"][0]).stat().st_size > 0
    md = (out / "report.md").read_text()
    assert "random-initialised" in md and "Wilson" in md
    assert f"the scripted expert succeeded on 2 of {tried} seeds" in md
    assert f"- machine: {report['machine']['cpu']}" in md and report["machine"]["cpu"]
    assert str(out / "report.md") in capsys.readouterr().out
    # a second run reuses every finished stage
    assert main(args) == 0
    assert "reusing" in capsys.readouterr().out
    # the reused dataset's expert figures come from its info.json, the same as the recording's
    assert json.loads((out / "report.json").read_text())["dataset"] == report["dataset"]


@pytest.mark.parametrize("field", ["chunk_size", "steps", "eval_episodes", "action_patch", "n_frames"])
def test_demo_config_refuses_non_positive_sizes(field):
    from tvfdit.demo import DemoConfig

    with pytest.raises(ValueError, match=f"DemoConfig.{field}=0 must be >= 1"):
        DemoConfig(**{field: 0})


def test_demo_config_refuses_negative_readout_tokens():
    from tvfdit.demo import DemoConfig

    with pytest.raises(ValueError, match=r"DemoConfig\.readout_tokens=-1 must be >= 0"):
        DemoConfig(readout_tokens=-1)


def test_demo_policy_config_resolves_chunk_and_readout_by_the_encoder_weights():
    from tvfdit.demo import DemoConfig, demo_policy_config

    offline = demo_policy_config(DemoConfig())  # tiny, random encoders: what the offline demo needs
    resolved = (offline.chunk_size, offline.adapter.readout_tokens, offline.adapter.patch_position)
    assert resolved == (100, 4, True)
    assert (offline.n_frames, offline.expert.action_patch) == (1, 4)  # 25 expert tokens, one frame
    paper = demo_policy_config(DemoConfig(preset="paper", weights="pretrained"))  # the paper's model
    assert (paper.chunk_size, paper.adapter.readout_tokens) == (32, 0)
    assert (paper.n_frames, paper.expert.action_patch) == (3, 1)
    custom = demo_policy_config(DemoConfig(n_frames=2, action_patch=5))
    assert (custom.n_frames, custom.expert.action_patch) == (2, 5)
    mine = demo_policy_config(DemoConfig(chunk_size=32, readout_tokens=0, patch_position=False))
    assert (mine.chunk_size, mine.adapter.readout_tokens, mine.adapter.patch_position) == (32, 0, False)
