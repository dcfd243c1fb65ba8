"""`tvfdit demo` end to end at a tiny budget, one test per stage: record -> cache -> train -> eval -> report.

The demo runs once per module (:func:`demo`); each test reads what one stage left behind.
"""

import contextlib
import io
import json

import pytest

pytest.importorskip("gym_aloha")

# a tiny budget; --chunk-size, --readout-tokens, --action-patch and --state-dim are shorthands for --set
ARGS = ["--episodes", "2", "--steps", "4", "--batch-size", "4", "--eval-episodes", "1",
        "--eval-max-steps", "8", "--videos", "1", "--no-progress", "--state-dim", "14", "--no-compile",
        "--chunk-size", "12", "--readout-tokens", "2", "--action-patch", "2"]  # fmt: skip


def _main(args):
    from tvfdit.cli import main

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = main(args)
    return rc, out.getvalue()


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """The demo's output folder, report, printed output and the second run's (which reuses every stage)."""
    out = tmp_path_factory.mktemp("demo") / "demo"
    args = ["demo", "--out", str(out), *ARGS]
    rc, printed = _main(args)
    assert rc == 0
    report = json.loads((out / "report.json").read_text())
    rc2, printed2 = _main(args)
    assert rc2 == 0
    return {"out": out, "report": report, "printed": printed, "printed2": printed2}


def _policy_meta(out):
    return json.loads((out / "train" / "policy" / "config.json").read_text())


@pytest.mark.slow
def test_record_stage(demo):
    out, report = demo["out"], demo["report"]
    assert report["dataset"]["episodes"] == 2
    tried = report["dataset"]["expert_seeds_tried"]  # seeds whose expert failed are tried and dropped
    assert tried >= 2 and report["dataset"]["expert_success_rate"] == pytest.approx(2 / tried)
    # the top camera's narrower view is recorded, travels with the checkpoint and is evaluated with
    info = json.loads((out / "dataset" / "meta" / "info.json").read_text())
    assert info["tvfdit"]["record_config"]["fovy"] == [["top", 45.0]]


@pytest.mark.slow
def test_cache_stage(demo):
    from tvfdit.data.feature_cache import default_cache_root

    out, report = demo["out"], demo["report"]
    assert set(report["stage_seconds"]) == {"record demonstrations", "feature cache", "train", "evaluate"}
    assert default_cache_root(out / "dataset").is_dir()  # the trainer read the frozen features from it


@pytest.mark.slow
def test_train_stage(demo):
    out, report = demo["out"], demo["report"]
    assert report["encoder_weights"] == "random" and "random" in report["encoder_weights_note"]
    assert report["training"]["steps"] == 4 and report["training"]["val_loss"] is not None
    assert (out / "train" / "policy" / "model.safetensors").is_file()
    assert report["training"]["state_dim"] == 14  # the state token path: stats, training, rollout input
    meta = _policy_meta(out)
    policy_meta = meta["policy"]
    assert policy_meta["state_dim"] == 14 and policy_meta["name"] == "tiny-demo"
    # --chunk-size reaches the policy
    assert report["training"]["chunk_size"] == policy_meta["chunk_size"] == 12
    # the read-out tokens reach the policy: trained, saved, and run by the runtime's engine in eval
    assert report["training"]["readout_tokens"] == policy_meta["readout"]["tokens"] == 2
    # --action-patch reaches the expert: 6 tokens of 2 actions each, trained, saved and evaluated
    assert report["training"]["action_patch"] == policy_meta["expert"]["action_patch"] == 2
    assert "state" in json.loads((out / "train" / "policy" / "normalization.json").read_text())
    assert meta["recorded_with"]["fovy"] == [["top", 45.0]]
    assert meta["trained_prompts"] == [report["prompt"]]  # the detailed prompt: eval's default


@pytest.mark.slow
def test_evaluate_stage(demo):
    out, report = demo["out"], demo["report"]
    assert report["evaluation"]["episodes"] == 1
    assert json.loads((out / "eval" / "report.json").read_text())["camera_fovy"] == {"top": 45.0}
    assert (out / "eval" / "report.json").is_file() and (out / "eval" / "joint_trajectories.png").is_file()
    assert (out / "eval" / report["evaluation"]["videos"][0]).stat().st_size > 0


@pytest.mark.slow
def test_report_stage(demo):
    out, report = demo["out"], demo["report"]
    tried = report["dataset"]["expert_seeds_tried"]
    md = (out / "report.md").read_text()
    assert "random-initialised" in md and "Wilson" in md
    assert f"the scripted expert succeeded on 2 of {tried} seeds" in md
    assert f"- machine: {report['machine']['cpu']}" in md and report["machine"]["cpu"]
    assert str(out / "report.md") in demo["printed"]


@pytest.mark.slow
def test_a_second_run_reuses_every_stage(demo):
    assert "reusing" in demo["printed2"]
    # the reused dataset's expert figures come from its info.json, the same as the recording's
    assert json.loads((demo["out"] / "report.json").read_text())["dataset"] == demo["report"]["dataset"]


@pytest.mark.parametrize("field", ["steps", "eval_episodes", "episodes", "batch_size", "query_every"])
def test_demo_config_refuses_non_positive_sizes(field):
    from tvfdit.demo import DemoConfig

    with pytest.raises(ValueError, match=f"DemoConfig.{field}=0 must be >= 1"):
        DemoConfig(**{field: 0})


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("chunk_size=0", r"PolicyConfig.chunk_size=0 must be >= 1"),
        ("expert.action_patch=0", r"ActionExpertConfig.action_patch=0 must be >= 1"),
        ("n_frames=0", r"PolicyConfig.n_frames=0 must be >= 1"),
        ("readout.tokens=-1", r"ReadoutConfig.tokens=-1 must be >= 1"),
        ("adapter.readout_tokens=4", "has no field 'readout_tokens'"),
    ],
)
def test_demo_config_refuses_bad_policy_overrides(override, message):
    from tvfdit.config import ConfigError
    from tvfdit.demo import DemoConfig

    with pytest.raises(ConfigError, match=message):  # at once, before anything is recorded
        DemoConfig(policy_overrides=(override,))


def test_demo_trains_the_preset_with_the_overrides():
    from tvfdit.config import get_preset
    from tvfdit.demo import DemoConfig, demo_policy_config

    offline = demo_policy_config(DemoConfig())  # tiny-demo, random encoders: what the offline demo needs
    assert offline == get_preset("tiny-demo", weights="random")
    resolved = (offline.chunk_size, offline.readout.tokens, offline.adapter.patch_position)
    assert resolved == (100, 4, True)
    assert (offline.n_frames, offline.expert.action_patch) == (1, 4)  # 25 expert tokens, one frame
    custom = demo_policy_config(DemoConfig(policy_overrides=("n_frames=2", "expert.action_patch=5")))
    assert (custom.n_frames, custom.expert.action_patch) == (2, 5)
    mine = demo_policy_config(
        DemoConfig(policy_overrides=("chunk_size=32", "readout=null", "adapter.patch_position=false"))
    )
    assert (mine.chunk_size, mine.readout, mine.adapter.patch_position) == (32, None, False)


@pytest.mark.parametrize("weights", ["pretrained", "random"])
def test_demo_with_the_paper_preset_trains_exactly_the_paper_model(weights):
    from tvfdit.config import get_preset
    from tvfdit.demo import DemoConfig, demo_policy_config

    paper = demo_policy_config(DemoConfig(preset="paper", weights=weights))
    assert paper == get_preset("paper", weights=weights)
    assert (paper.chunk_size, paper.readout, paper.adapter.patch_position) == (32, None, False)
    assert (paper.n_frames, paper.expert.action_patch) == (3, 1)


def test_demo_flags_are_shorthands_for_set():
    from tvfdit.cli import build_parser
    from tvfdit.cli.demo import _alias_overrides

    args = build_parser().parse_args(
        ["demo", "--chunk-size", "12", "--no-patch-position", "--readout-tokens", "0", "--frames", "2"]
    )
    assert _alias_overrides(args) == [
        "chunk_size=12",
        "adapter.patch_position=false",
        "readout=null",
        "n_frames=2",
    ]
    args = build_parser().parse_args(["demo", "--readout-tokens", "3", "--set", "state_dim=14"])
    assert _alias_overrides(args) == ["readout.tokens=3"] and args.policy_overrides == ["state_dim=14"]
    assert _alias_overrides(build_parser().parse_args(["demo"])) == []  # the preset's, unchanged
