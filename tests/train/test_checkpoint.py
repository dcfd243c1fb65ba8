"""Checkpoint files: atomic writes, keep-last-K, optimizer and RNG round trips without pickle."""

from __future__ import annotations

import random

import numpy as np
import pytest
import torch
from torch import nn

from tvfdit.train import checkpoint as ckpt


def _write(root, step, value, keep=3, fail=False):
    def write(tmp):
        ckpt.save_tensors(tmp / "trainable.safetensors", {"w": torch.full((3,), float(value))})
        if fail:
            raise OSError("disk full (simulated crash mid-write)")
        ckpt.save_tensors(tmp / "ema.safetensors", {"w": torch.full((3,), float(value))})

    return ckpt.write_checkpoint(root, step, write, {"step": step}, keep)


def test_interrupted_write_leaves_the_previous_checkpoint_usable(tmp_path):
    root = tmp_path / "checkpoints"
    first = _write(root, 100, 1.0)
    with pytest.raises(OSError, match="simulated"):
        _write(root, 200, 2.0, fail=True)
    assert ckpt.latest_checkpoint(root) == first  # the half-written step 200 is not a checkpoint
    assert (root / ".tmp-step-000000200").exists()
    assert torch.equal(ckpt.load_tensors(first / "ema.safetensors")["w"], torch.ones(3))
    second = _write(root, 200, 2.0)  # the next save clears the stale temporary directory
    assert ckpt.latest_checkpoint(root) == second and not list(root.glob(".tmp-*"))


def test_keep_last_k_and_resave(tmp_path):
    root = tmp_path / "checkpoints"
    for step in (2, 4, 6, 8):
        _write(root, step, step, keep=2)
    assert [d.name for d in ckpt.list_checkpoints(root)] == ["step-000000006", "step-000000008"]
    _write(root, 8, 9.0, keep=2)  # same step again: replaced whole
    assert ckpt.load_tensors(root / "step-000000008" / "ema.safetensors")["w"][0] == 9.0


def test_optimizer_state_round_trip_is_exact(tmp_path):
    torch.manual_seed(0)
    model = nn.Linear(4, 3)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, betas=(0.8, 0.95), weight_decay=0.1)
    for _ in range(3):
        model(torch.randn(5, 4)).pow(2).sum().backward()
        opt.step()
        opt.zero_grad()
    tensors, meta = ckpt.optimizer_to_files(opt.state_dict())
    ckpt.save_tensors(tmp_path / "o.safetensors", tensors)
    ckpt.write_json(tmp_path / "o.json", meta)
    clone = nn.Linear(4, 3)
    clone.load_state_dict(model.state_dict())
    opt2 = torch.optim.AdamW(clone.parameters(), lr=5.0)
    import json

    sd = ckpt.optimizer_from_files(
        ckpt.load_tensors(tmp_path / "o.safetensors"), json.loads((tmp_path / "o.json").read_text())
    )
    opt2.load_state_dict(sd)
    assert opt2.param_groups[0]["betas"] == (0.8, 0.95) and opt2.param_groups[0]["lr"] == 1e-3
    x = torch.randn(5, 4)
    for m, o in ((model, opt), (clone, opt2)):
        m(x).pow(2).sum().backward()
        o.step()
    assert torch.equal(model.weight, clone.weight)


def test_rng_state_round_trip():
    gen = torch.Generator().manual_seed(7)
    tensors, meta = ckpt.rng_state(gen)
    import json

    meta = json.loads(json.dumps(meta))  # what the file holds
    want = (torch.rand(3), np.random.rand(3), random.random(), torch.rand(2, generator=gen))
    torch.manual_seed(123), np.random.seed(123), random.seed(123), gen.manual_seed(123)
    ckpt.set_rng_state(gen, tensors, meta)
    got = (torch.rand(3), np.random.rand(3), random.random(), torch.rand(2, generator=gen))
    assert torch.equal(want[0], got[0]) and np.array_equal(want[1], got[1])
    assert want[2] == got[2] and torch.equal(want[3], got[3])


def test_commit_fsyncs_every_file_and_directory_around_the_rename(tmp_path, monkeypatch):
    import tvfdit.fsio as fsio

    events = []
    monkeypatch.setattr(fsio, "fsync_file", lambda p: events.append(("file", p.name)))
    monkeypatch.setattr(fsio, "fsync_dir", lambda p: events.append(("dir", p.name)))
    monkeypatch.setattr(ckpt, "fsync_dir", lambda p: events.append(("dir", p.name)))
    real_replace = fsio.os.replace

    def replace(src, dst):
        events.append(("rename", f"{fsio.Path(src).name}->{fsio.Path(dst).name}"))
        real_replace(src, dst)

    monkeypatch.setattr(fsio.os, "replace", replace)
    _write(tmp_path / "checkpoints", 100, 1.0)
    commit = events.index(("rename", ".tmp-step-000000100->step-000000100"))
    before, after = events[:commit], events[commit + 1 :]
    for name in ("trainable.safetensors", "ema.safetensors", "state.json"):
        assert ("file", name) in before
    assert ("dir", ".tmp-step-000000100") in before  # the new directory's entries
    assert ("rename", ".state.json.tmp-" + str(fsio.os.getpid()) + "->state.json") in before
    assert ("dir", "checkpoints") in after  # the rename itself


def test_a_damaged_file_is_a_checkpoint_error_naming_it(tmp_path):
    path = _write(tmp_path / "checkpoints", 100, 1.0)
    weights = path / "ema.safetensors"
    weights.write_bytes(weights.read_bytes()[:20])
    with pytest.raises(ckpt.CheckpointError, match=r"ema\.safetensors is not a readable safetensors file"):
        ckpt.load_tensors(weights)
    with pytest.raises(ckpt.CheckpointError, match=r"ema\.safetensors does not match its SHA-256"):
        ckpt.verify_checkpoint(path)  # state.json records every file's hash
    assert ckpt.resume_checkpoint(tmp_path / "nothing-yet") is None


def test_a_checkpoint_without_its_file_manifest_is_damaged(tmp_path):
    import json

    path = _write(tmp_path / "checkpoints", 100, 1.0)
    state = json.loads((path / "state.json").read_text())
    del state["files"]
    (path / "state.json").write_text(json.dumps(state))
    with pytest.raises(ckpt.CheckpointError, match=r"state\.json holds no file manifest"):
        ckpt.verify_checkpoint(path)
