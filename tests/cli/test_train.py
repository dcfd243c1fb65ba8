"""The command line: a user's mistake is one line naming the fix (exit 2, no traceback; --debug shows
it), --camera maps a dataset's cameras to the policy's, and train guards its run directory."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tvfdit.cli import main
from tvfdit.data.errors import MissingFeatureError

SIZE = (32, 48)
KEYS = ("observation.images.cam_high", "observation.images.cam_left_wrist")
# tiny with one adapter block and two expert blocks: fast steps
FAST = [
    "--preset",
    "tiny",
    "--recipe",
    "tiny",
    "--weights",
    "random",
    "--set",
    "adapter.layers=1",
    "--set",
    "expert.layers=2",
]


@pytest.fixture(scope="module")
def two_cameras(tmp_path_factory) -> Path:
    """A LeRobot v3 dataset with the cameras cam_high and cam_left_wrist only (no right wrist)."""
    from tvfdit.data.lerobot_v3_write import LeRobotV3Writer, vector_feature, video_feature
    from tvfdit.data.video import VideoEncoding

    root = tmp_path_factory.mktemp("cli") / "two-cams"
    feats = {key: video_feature(*SIZE) for key in KEYS} | {"action": vector_feature(14)}
    with LeRobotV3Writer(root, 50, feats, robot_type="aloha", encoding=VideoEncoding(lossless=True)) as w:
        for ep in range(2):
            t = np.arange(8)[:, None]
            data = {key: np.full((8, *SIZE, 3), 30 * ep + 60 * c, np.uint8) for c, key in enumerate(KEYS)}
            data["action"] = np.sin(0.3 * t + ep + np.arange(14)[None]).astype(np.float32)
            w.add_episode(data, task="transfer the cube")
    return root


@pytest.fixture(scope="module")
def with_state(tmp_path_factory) -> Path:
    """A LeRobot v3 dataset with the cameras cam_high and cam_left_wrist and a 14-dim observation.state."""
    from tvfdit.data.lerobot_v3_write import LeRobotV3Writer, vector_feature, video_feature
    from tvfdit.data.video import VideoEncoding

    root = tmp_path_factory.mktemp("cli") / "with-state"
    feats = {key: video_feature(*SIZE) for key in KEYS}
    feats |= {"action": vector_feature(14), "observation.state": vector_feature(14)}
    with LeRobotV3Writer(root, 50, feats, robot_type="aloha", encoding=VideoEncoding(lossless=True)) as w:
        for ep in range(2):
            t = np.arange(8)[:, None]
            data = {key: np.full((8, *SIZE, 3), 30 * ep + 60 * c, np.uint8) for c, key in enumerate(KEYS)}
            data["action"] = np.sin(0.3 * t + ep + np.arange(14)[None]).astype(np.float32)
            data["observation.state"] = data["action"] - 0.1
            w.add_episode(data, task="transfer the cube")
    return root


def _train(dataset: Path, out: Path, *extra: str) -> list[str]:
    return ["train", "--dataset", str(dataset), "--out", str(out), *FAST, "--steps", "2", "--batch-size", "2",
            "--val-every", "0", "--checkpoint-every", "1", "--no-progress", "--no-cache", *extra]  # fmt: skip


def _error_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "Traceback" not in err, err
    return err


def test_a_missing_camera_is_one_line_naming_the_cameras_and_the_flag(two_cameras, tmp_path):
    """The real entry point, as a user runs it: no traceback, exit 2, the fix is a command-line flag."""
    proc = subprocess.run([sys.executable, "-m", "tvfdit", *_train(two_cameras, tmp_path / "run")],
                          capture_output=True, text=True, timeout=300)  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    err = proc.stderr.strip()
    assert "Traceback" not in err and "\n" not in err, err
    assert err.startswith("tvfdit train: error:")
    assert "cam_high, cam_left_wrist" in err and "right_wrist <- cam_right_wrist" in err
    assert "--camera top=cam_high --camera left_wrist=cam_left_wrist" in err
    assert "SampleConfig" not in err


def test_debug_shows_the_traceback(two_cameras, tmp_path):
    for argv in (
        ["--debug", *_train(two_cameras, tmp_path / "a")],
        [*_train(two_cameras, tmp_path / "b"), "--debug"],
    ):
        with pytest.raises(MissingFeatureError, match="--camera"):
            main(argv)


def test_a_wrong_camera_key_or_option_names_the_fix(two_cameras, tmp_path, capsys):
    assert main(_train(two_cameras, tmp_path / "run", "--camera", "top=cam_hgh")) == 2
    assert "Did you mean 'cam_high'?" in _error_line(capsys)
    assert main(_train(two_cameras, tmp_path / "run", "--camera", "top")) == 2
    assert "write NAME=DATASET_KEY" in _error_line(capsys)
    assert (
        main(_train(two_cameras, tmp_path / "run", "--camera", "top=cam_high", "--set", 'cameras=["top"]'))
        == 2
    )
    assert "use --camera alone" in _error_line(capsys)


def test_cache_takes_camera_too(two_cameras, tmp_path, capsys):
    cache = ["cache", "--dataset", str(two_cameras), "--preset", "tiny", "--weights", "random",
             "--out", str(tmp_path / "cache")]  # fmt: skip
    assert main(cache) == 2
    assert "--camera top=cam_high" in _error_line(capsys)
    assert (
        main([*cache, "--camera", "top=cam_high", "--camera", "left_wrist=observation.images.cam_left_wrist"])
        == 0
    )
    assert "feature cache ready" in capsys.readouterr().out


@pytest.mark.slow
def test_train_with_camera_then_guard_the_run_directory(two_cameras, tmp_path, capsys):
    run = tmp_path / "run"
    cams = ["--camera", "top=cam_high", "--camera", "left_wrist=cam_left_wrist"]
    assert main(_train(two_cameras, run, *cams)) == 0
    config = json.loads((run / "policy" / "config.json").read_text())["policy"]
    assert config["cameras"] == ["top", "left_wrist"]  # the policy follows --camera
    state = json.loads((run / "checkpoints" / "step-000000002" / "state.json").read_text())
    assert state["cameras"] == [["top", KEYS[0]], ["left_wrist", KEYS[1]]]
    capsys.readouterr()
    # the same command again would start a new run over the old one
    assert main(_train(two_cameras, run, *cams)) == 2
    assert "--resume" in _error_line(capsys) and (run / "checkpoints" / "step-000000002").is_dir()
    # a resume refuses what differs from the run, naming the old and new value
    for extra, want in (
        (["--set", "chunk_size=16"], '--policy-overrides: run ["adapter.layers=1", "expert.layers=2"], now'),
        (["--prompt", "stack the cubes"], '--prompt: run null, now "stack the cubes"'),
        (["--camera", "right_wrist=cam_high"], "--camera"),
    ):
        assert main(_train(two_cameras, run, *cams, "--resume", *extra)) == 2
        assert want in _error_line(capsys)
    assert main(_train(two_cameras, run, *cams, "--resume", "--steps", "3")) == 0  # only --steps may change
    assert json.loads((run / "checkpoints" / "step-000000003" / "state.json").read_text())["step"] == 3
    assert main(_train(two_cameras, run, "--overwrite", *cams)) == 0
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["step-000000001", "step-000000002"]
    assert [json.loads(ln)["step"] for ln in (run / "metrics.jsonl").read_text().splitlines()] == [2]


def test_resume_refuses_another_preset(two_cameras, tmp_path, capsys):
    """Left out on resume, --preset is the run's (its options.toml); given as another, it is refused."""
    run = tmp_path / "run"
    cams = ["--camera", "top=cam_high", "--camera", "left_wrist=cam_left_wrist"]
    assert main(_train(two_cameras, run, *cams)) == 0
    capsys.readouterr()
    argv = _train(two_cameras, run, *cams, "--resume")
    at = argv.index("--preset")
    argv[at + 1] = "paper"
    assert main(argv) == 2
    assert '--preset: run "tiny", now "paper"' in _error_line(capsys)


def test_too_few_samples_for_a_batch_is_one_line(two_cameras, tmp_path, capsys):
    cams = ["--camera", "top=cam_high", "--camera", "left_wrist=cam_left_wrist"]
    assert main(_train(two_cameras, tmp_path / "run", *cams, "--batch-size", "64")) == 2
    assert "fewer than one micro-batch of 64" in _error_line(capsys)


def test_a_state_dim_unlike_the_datasets_is_one_line_naming_the_option(
    with_state, two_cameras, tmp_path, capsys
):
    cams = ["--camera", "top=cam_high", "--camera", "left_wrist=cam_left_wrist"]
    assert main(_train(with_state, tmp_path / "run", *cams, "--state-dim", "7")) == 2
    err = _error_line(capsys)
    assert "--state-dim 7" in err and "observation.state has 14 dimensions" in err and str(with_state) in err
    assert "--state-dim 14" in err and "--state-dim 0" in err
    assert not (tmp_path / "run").exists()  # refused before the run directory is made
    assert main(_train(two_cameras, tmp_path / "run", *cams, "--state-dim", "14")) == 2
    err = _error_line(capsys)
    assert "--state-dim 14" in err and "has no observation.state" in err and "--state-dim 0" in err
    assert main(_train(with_state, tmp_path / "run", *cams, "--set", "action_dim=7")) == 2
    err = _error_line(capsys)
    assert err.endswith("--set action_dim=7 predicts 7-dim actions, but the action of "
                        f"{with_state} has 14 dimensions; give --set action_dim=14")  # fmt: skip


def test_train_cli_set_reaches_the_policy_config(tmp_path):
    from tvfdit.cli import build_parser
    from tvfdit.cli.run_options import resolve
    from tvfdit.cli.train import _configs

    argv = ["train", "--dataset", "d", "--out", str(tmp_path), "--preset", "tiny",
            "--set", "readout.tokens=4", "--set", "chunk_size=100"]  # fmt: skip
    args = build_parser().parse_args(argv)
    resolve(args, args.parser, ("dataset", "out"))  # the defaults, as tvfdit train fills them
    _, policy_cfg, _ = _configs(args)
    assert policy_cfg.readout.tokens == 4 and policy_cfg.chunk_size == 100
