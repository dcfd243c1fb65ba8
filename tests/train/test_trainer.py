"""The trainer: exact resume, loss goes down (CLI, feature cache), EMA policy saved, 2-process DDP."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from helpers import shallow
from tvfdit import cli
from tvfdit.config import get_preset
from tvfdit.data.feature_cache import build_cache
from tvfdit.data.lerobot_v3 import LeRobotV3Dataset
from tvfdit.data.windows import SampleConfig, TrainingSamples
from tvfdit.models import TVFDiTPolicy
from tvfdit.train.trainer import Trainer, seeded_policy


def _trainer(recipe, root, run_dir, cfg=None, **kw) -> Trainer:
    return Trainer(recipe, cfg or get_preset("tiny"), LeRobotV3Dataset(root), run_dir, progress=False,
                   log=lambda *a: None, **kw)  # fmt: skip


def _build_cache(root, out, seed):
    cfg = get_preset("tiny")
    policy = seeded_policy(cfg, seed)
    samples = TrainingSamples(LeRobotV3Dataset(root), SampleConfig.from_policy(cfg), load_images=False)
    build_cache(samples, policy.encoders, cfg, out, progress=False, log=lambda *a: None)
    return out


def _losses(history) -> dict[tuple[str, int], float]:
    return {(r["kind"], r["step"]): r["loss"] for r in history}


@pytest.mark.slow
def test_resumed_run_matches_an_uninterrupted_one(dataset_root, small_recipe, tmp_path):
    cache = _build_cache(dataset_root, tmp_path / "cache", small_recipe.seed)  # fast steps
    full = _trainer(small_recipe, dataset_root, tmp_path / "a", cache=cache).fit()
    # stopped after step 6: the checkpoint of step 4 survives, steps 5-6 are lost and redone
    first = _trainer(small_recipe, dataset_root, tmp_path / "b", cache=cache).fit(stop_at=6)
    resumed = _trainer(small_recipe, dataset_root, tmp_path / "b", cache=cache, resume=True)
    assert (resumed.step, resumed.update) == (4, 2)
    second = resumed.fit()
    combined = {k: v for k, v in _losses(first).items() if k[1] <= 4} | _losses(second)
    want = _losses(full)
    assert combined.keys() == want.keys() and len(want) == 8 + 3  # 8 train steps, val at 0, 4, 8
    for k, v in want.items():
        assert abs(combined[k] - v) <= 1e-6, k
    assert len({round(v, 6) for k, v in want.items() if k[0] == "train"}) == 8  # the losses do vary
    a = load_file(str(tmp_path / "a" / "policy" / "model.safetensors"))
    b = load_file(str(tmp_path / "b" / "policy" / "model.safetensors"))
    assert all(torch.allclose(a[k], b[k], atol=1e-6, rtol=0) for k in a)
    steps = [json.loads(ln)["step"] for ln in (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()]
    assert steps == [
        json.loads(ln)["step"] for ln in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()
    ]


def test_state_token_is_trained_with_the_training_split_state_statistics(
    dataset_root, small_recipe, tmp_path
):
    from tvfdit.data.stats import dataset_stats

    ds = LeRobotV3Dataset(dataset_root)
    policy_cfg = get_preset("tiny").replace(state_dim=14)
    trainer = Trainer(small_recipe.replace(steps=2, val_every=0, checkpoint_every=0), policy_cfg, ds, tmp_path / "run",
                      progress=False, log=lambda *a: None)  # fmt: skip
    want = dataset_stats(ds, "observation.state", trainer.data.parts[0].train_episodes)
    assert (
        list(trainer.data.parts[0].train_episodes) != ds.episode_indices
    )  # the statistics exclude validation
    assert trainer.policy.state_stats["min"] == pytest.approx(want["min"].tolist())
    assert trainer.policy.state_stats["max"] == pytest.approx(want["max"].tolist())
    trainer.fit()
    loaded = TVFDiTPolicy.from_pretrained(tmp_path / "run" / "policy")
    assert loaded.config.state_dim == 14
    assert loaded.state_stats["max"] == pytest.approx(want["max"].tolist())


@pytest.mark.slow
def test_cli_cache_then_train_reduces_train_and_val_loss(dataset_root, tmp_path, capsys):
    root = tmp_path / "ds"
    root.symlink_to(dataset_root, target_is_directory=True)  # its own cache next to it
    assert cli.main(["cache", "--dataset", str(root), "--preset", "tiny", "--weights", "random"]) == 0
    run = tmp_path / "run"
    args = ["train", "--dataset", str(root), "--preset", "tiny", "--out", str(run), "--steps", "60",
            "--val-fraction", "0.25", "--val-every", "30", "--checkpoint-every", "30", "--no-progress"]  # fmt: skip
    assert cli.main(args) == 0
    out = capsys.readouterr().out
    assert "training on the feature cache" in out and "cached features" in out
    recs = [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines()]
    train = [r["loss"] for r in recs if r["kind"] == "train"]
    val = [r for r in recs if r["kind"] == "val"]
    assert [r["step"] for r in val] == [0, 30, 60]
    assert sum(train[-2:]) / 2 < 0.6 * sum(train[:2]) / 2
    assert val[-1]["loss"] < 0.8 * val[0]["loss"] and val[-1]["loss_ema"] < 0.8 * val[0]["loss_ema"]
    # the deployed policy holds the EMA weights of the last checkpoint, not the raw ones
    policy = TVFDiTPolicy.from_pretrained(run / "policy")
    last = run / "checkpoints" / "step-000000060"
    ema, raw = load_file(str(last / "ema.safetensors")), load_file(str(last / "trainable.safetensors"))
    params = dict(policy.named_parameters())
    assert all(torch.equal(params[k], ema[f"shadow.{k}"]) for k in raw)
    assert any(not torch.equal(params[k], raw[k]) for k in raw)
    assert policy.has_normalization
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["step-000000030", "step-000000060"]
    assert not [p for p in last.rglob("*") if p.suffix in (".pt", ".pth", ".pkl", ".bin")]  # no pickle


@pytest.mark.slow
def test_two_process_accelerate_run_keeps_replicas_identical(dataset_root, tmp_path):
    run = tmp_path / "run"
    accelerate = Path(sys.executable).parent / "accelerate"
    # --multi_gpu runs torchrun; without CUDA the processes train on the CPU with gloo
    cmd = [str(accelerate), "launch", "--multi_gpu", "--num_processes", "2", "--num_machines", "1",
           "--mixed_precision", "no", "--dynamo_backend", "no", "-m", "tvfdit", "train",
           "--dataset", str(dataset_root), "--preset", "tiny", "--out", str(run), "--steps", "4",
           "--batch-size", "2", "--grad-accum", "2", "--checkpoint-every", "2", "--val-every", "0",
           "--no-cache", "--no-progress", "--cpu"]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    for step in ("step-000000002", "step-000000004"):
        ck = run / "checkpoints" / step
        assert json.loads((ck / "state.json").read_text())["world_size"] == 2
        digests = [json.loads((ck / f"rng_rank{r}.json").read_text())["weights_sha256"] for r in (0, 1)]
        assert digests[0] == digests[1]
    noise = [load_file(str(ck / f"rng_rank{r}.safetensors"))["noise"] for r in (0, 1)]
    assert not torch.equal(noise[0], noise[1])  # each process draws its own flow-matching noise
    d2 = json.loads((run / "checkpoints" / "step-000000002" / "rng_rank0.json").read_text())["weights_sha256"]
    assert d2 != digests[0]  # and the weights did train between the checkpoints
    assert (run / "policy" / "model.safetensors").is_file()


@pytest.mark.slow
def test_compiled_training_step_matches_eager(dataset_root, small_recipe, tmp_path):
    recipe = small_recipe.replace(steps=2, val_every=0, checkpoint_every=0)
    cache = _build_cache(dataset_root, tmp_path / "cache", recipe.seed)
    cfg = shallow(get_preset("tiny"), encoders=False)  # the cache's encoders, a third of the graph to compile
    eager = _trainer(recipe, dataset_root, tmp_path / "a", cfg, cache=cache).fit()
    compiled = _trainer(recipe.replace(compile=True), dataset_root, tmp_path / "b", cfg, cache=cache).fit()
    a, b = _losses(eager), _losses(compiled)
    assert a.keys() == b.keys() and len(a) == 2
    for k in a:
        assert abs(a[k] - b[k]) <= 1e-4, (k, a[k], b[k])
