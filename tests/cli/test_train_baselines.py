"""Every preset trains and evaluates through the same commands: 2 ``tvfdit train`` steps of each CPU-sized
baseline on a small dataset, then ``tvfdit eval`` of the policy it wrote."""

from __future__ import annotations

import json

import pytest

from tvfdit.cli import main

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from tvfdit.train.bench import synthetic_dataset

    return synthetic_dataset(tmp_path_factory.mktemp("baselines") / "ds", (32, 32), episodes=2, frames=12)


@pytest.mark.parametrize("preset", ["smolvlm2-tiny", "dinov3-smollm2-tiny"])
def test_a_tiny_baseline_trains_and_evaluates(preset, dataset, tmp_path, capsys):
    run = tmp_path / "run"
    # no --weights: the preset's default (random); the SmolVLM2 baseline has no feature cache to use
    argv = ["train", "--dataset", str(dataset), "--out", str(run), "--preset", preset, "--steps", "2",
            "--batch-size", "2", "--val-every", "0", "--checkpoint-every", "1", "--no-progress"]  # fmt: skip
    assert main(argv) == 0
    config = json.loads((run / "policy" / "config.json").read_text())
    assert config["policy"]["name"] == preset and config["encoder_weights"] == "random"
    capsys.readouterr()
    pytest.importorskip("gym_aloha")
    argv = ["eval", "--checkpoint", str(run / "policy"), "--episodes", "1", "--videos", "0",
            "--max-steps", "40", "--query-every", "20", "--out", str(tmp_path / "eval"), "--json"]  # fmt: skip
    assert main(argv) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["episodes"] == 1 and report["preset"] == preset
    assert report["per_episode"][0]["steps"] == 40
