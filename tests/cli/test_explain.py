"""``tvfdit explain``: a saved tiny policy's attention maps as PNGs (one per prompt token and the mean),
``explain.json`` and the episode's MP4; mistakes name the fix."""

from __future__ import annotations

import json

import pytest

from tvfdit.cli import main


@pytest.fixture(scope="module")
def checkpoint_and_dataset(tmp_path_factory):
    import torch

    from helpers import shallow, unit_stats
    from tvfdit.config import get_preset
    from tvfdit.models import TVFDiTPolicy
    from tvfdit.train.bench import synthetic_dataset

    root = tmp_path_factory.mktemp("explain")
    torch.manual_seed(0)
    policy = TVFDiTPolicy(shallow(get_preset("tiny")))
    policy.set_normalization(unit_stats(14))
    policy.save_pretrained(root / "policy")
    return root / "policy", synthetic_dataset(root / "ds", (32, 32), episodes=1, frames=8)


def test_explain_writes_a_png_per_token_the_mean_and_a_video(checkpoint_and_dataset, tmp_path, capsys):
    ckpt, ds = checkpoint_and_dataset
    out = tmp_path / "maps"
    argv = ["explain", "--checkpoint", str(ckpt), "--dataset", str(ds), "--episode", "0", "--frame", "5",
            "--prompt", "lift", "--out", str(out), "--video", "--video-stride", "2"]  # fmt: skip
    assert main(argv) == 0
    summary = json.loads((out / "explain.json").read_text())
    assert summary["tokens"][:5] == ["l", "i", "f", "t", "</s>"] and sum(summary["real_tokens"]) == 5
    assert summary["grid"] == [7, 7] and summary["layer"] == 0 and summary["heads"] == 4  # shallow: 1 block
    assert summary["pngs"] == ["mean.png", "token_00_l.png", "token_01_i.png", "token_02_f.png",
                               "token_03_t.png", "token_04_s.png"]  # fmt: skip
    for png in summary["pngs"]:
        assert (out / png).read_bytes()[:4] == b"\x89PNG"
    assert summary["video"] == "episode_000_attention.mp4" and (out / summary["video"]).stat().st_size > 500
    assert "attention maps of 5 prompt tokens" in capsys.readouterr().out


def test_explain_names_a_frame_or_layer_out_of_range(checkpoint_and_dataset, tmp_path, capsys):
    ckpt, ds = checkpoint_and_dataset
    base = ["explain", "--checkpoint", str(ckpt), "--dataset", str(ds), "--out", str(tmp_path)]
    assert main([*base, "--frame", "8"]) == 2
    assert "--frame 8: episode 0 has frames 0..7" in capsys.readouterr().err
    assert main([*base, "--layer", "3"]) == 2
    assert "--layer 3: the adapter has 1 blocks" in capsys.readouterr().err
