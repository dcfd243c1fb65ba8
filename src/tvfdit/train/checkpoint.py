"""Training checkpoints: safetensors for tensors, JSON for the rest, written atomically. No pickle.

A checkpoint is a directory ``RUN_DIR/checkpoints/step-000001000/``::

    policy/                  # save_pretrained() with the EMA weights: what eval and deployment load
    trainable.safetensors    # the raw (non-EMA) trainable weights
    ema.safetensors          # EMA shadow weights + update count
    optimizer.safetensors    # AdamW moments and step counts ...
    optimizer.json           # ... and its param groups (lr, betas, ...)
    rng_rank0.safetensors    # torch / CUDA / numpy / flow-noise generator states of each process ...
    rng_rank0.json           # ... and python's ``random`` state, numpy's scalars, a digest of the weights
    state.json               # step, optimizer update, sampler position, configs (written last)

It is assembled in ``.tmp-step-...`` and renamed into place only when complete, so a crash mid-write
leaves the previous checkpoint untouched; a later save removes the stale temporary directory. Every
file and directory is fsynced before the rename and the parent after it, so a power cut cannot leave
a renamed checkpoint with empty files. ``state.json`` holds the SHA-256 of every other file
(``files``); :func:`resume_checkpoint` verifies them, and the trainable weights' digest, and skips a
damaged checkpoint for the newest intact one with a :class:`DamagedCheckpointWarning`.
"""

from __future__ import annotations

import hashlib
import json
import random
import shutil
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from tvfdit.fsio import fsync_dir, replace_dir, write_json

STEP_PREFIX = "step-"
STATE_FILE = "state.json"


class CheckpointError(Exception):
    """A checkpoint cannot be used: every one in a run directory is damaged, or one is incomplete."""


class DamagedCheckpointWarning(UserWarning):
    """A damaged checkpoint was skipped for an older, intact one."""


# ---------------------------------------------------------------------------------------------- files
def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            h.update(chunk)
    return h.hexdigest()


def file_manifest(root: Path) -> dict[str, str]:
    """``{relative posix path: sha256}`` of every file under ``root`` except ``state.json``."""
    files = sorted(p for p in root.rglob("*") if p.is_file() and p.name != STATE_FILE)
    return {p.relative_to(root).as_posix(): file_sha256(p) for p in files}


def save_tensors(path: Path, tensors: dict[str, torch.Tensor]) -> None:
    from safetensors.torch import save_file

    save_file({k: v.detach().to("cpu").contiguous() for k, v in tensors.items()}, str(path))


def load_tensors(path: Path) -> dict[str, torch.Tensor]:
    """A checkpoint's safetensors file; :class:`CheckpointError` naming it when missing or unreadable."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    if not path.is_file():
        raise CheckpointError(f"checkpoint file {path} is missing; the checkpoint is incomplete")
    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError) as e:
        raise CheckpointError(f"{path} is not a readable safetensors file ({e})") from e


def step_dir_name(step: int) -> str:
    return f"{STEP_PREFIX}{step:09d}"


def list_checkpoints(root: Path) -> list[Path]:
    """Checkpoint directories ``step-N`` under ``root``, oldest first (temporary directories are
    ignored). Only a complete checkpoint is renamed into place, so one without ``state.json`` is damaged:
    it is listed, and :func:`verify_checkpoint` says so."""
    if not root.is_dir():
        return []
    dirs = [
        d for d in root.iterdir()
        if d.is_dir() and d.name.startswith(STEP_PREFIX) and d.name.removeprefix(STEP_PREFIX).isdigit()
    ]  # fmt: skip
    return sorted(dirs, key=lambda d: int(d.name.removeprefix(STEP_PREFIX)))


def latest_checkpoint(root: Path) -> Path | None:
    found = list_checkpoints(root)
    return found[-1] if found else None


def read_json(path: Path) -> Any:
    """A checkpoint's JSON file; :class:`CheckpointError` naming it when it is missing or not JSON."""
    try:
        return json.loads(path.read_text())
    except FileNotFoundError as e:
        raise CheckpointError(f"{path} is missing") from e
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{path} is not valid JSON ({e})") from e


def verify_checkpoint(path: Path) -> dict[str, Any]:
    """``state.json`` of the checkpoint ``path`` once every file matches its recorded SHA-256 and the
    trainable weights match their digest; :class:`CheckpointError` saying what is damaged otherwise."""
    state = read_json(path / STATE_FILE)
    if not isinstance(state, dict) or "step" not in state:
        raise CheckpointError(f"{path / STATE_FILE} holds no training state")
    if not isinstance(state.get("files"), dict):
        raise CheckpointError(f"{path / STATE_FILE} holds no file manifest (files)")
    for rel, want in state["files"].items():
        file = path / rel
        if not file.is_file():
            raise CheckpointError(f"{file} is missing")
        if file_sha256(file) != want:
            raise CheckpointError(f"{file} does not match its SHA-256 in {STATE_FILE} (a changed byte)")
    rng = path / "rng_rank0.json"  # the trainer's: the digest of the trainable weights it saved
    digest = read_json(rng).get("weights_sha256") if rng.is_file() else None
    if digest is not None and tensors_sha256(load_tensors(path / "trainable.safetensors")) != digest:
        raise CheckpointError(f"{path / 'trainable.safetensors'} does not match its weights_sha256")
    return state


def resume_checkpoint(root: Path) -> Path | None:
    """The newest intact checkpoint under ``root`` (None: there is none yet).

    A damaged newer one is skipped with a :class:`DamagedCheckpointWarning` naming it; when every
    checkpoint is damaged, :class:`CheckpointError` names them and the way out.
    """
    found = list_checkpoints(root)
    damaged: list[str] = []
    for path in reversed(found):
        try:
            verify_checkpoint(path)
        except CheckpointError as e:
            damaged.append(str(e))
            continue
        for reason in damaged:
            warnings.warn(
                f"skipping a damaged checkpoint: {reason}; resuming from {path}",
                DamagedCheckpointWarning,
                stacklevel=2,
            )
        return path
    if found:
        raise CheckpointError(
            f"no intact checkpoint under {root} to resume from: {'; '.join(damaged)}. Restore the run from "
            "a backup, or start it over (tvfdit train --overwrite, or another --out)"
        )
    return None


def begin_checkpoint(root: Path, step: int) -> Path:
    """A fresh temporary directory for the checkpoint of ``step`` (stale ones are removed)."""
    root.mkdir(parents=True, exist_ok=True)
    for stale in root.glob(f".tmp-{STEP_PREFIX}*"):
        shutil.rmtree(stale, ignore_errors=True)
    tmp = root / f".tmp-{step_dir_name(step)}"
    tmp.mkdir()
    return tmp


def commit_checkpoint(tmp: Path, state: dict[str, Any], keep: int) -> Path:
    """Record every file's SHA-256 in ``state.json`` (written last), move ``tmp`` into place durably
    (:func:`~tvfdit.fsio.replace_dir`: fsynced before the rename, the parent after it), drop all but
    the newest ``keep``."""
    write_json(tmp / STATE_FILE, {**state, "files": file_manifest(tmp)})
    final = tmp.parent / tmp.name.removeprefix(".tmp-")
    replace_dir(tmp, final)  # re-saving the same step: the old one goes only once the new one is in place
    for old in list_checkpoints(final.parent)[:-keep]:
        shutil.rmtree(old, ignore_errors=True)
    fsync_dir(final.parent)
    return final


def write_checkpoint(
    root: Path, step: int, write: Callable[[Path], None], state: dict[str, Any], keep: int
) -> Path:
    """Single-process convenience: :func:`begin_checkpoint`, ``write(tmp)``, :func:`commit_checkpoint`."""
    tmp = begin_checkpoint(root, step)
    write(tmp)
    return commit_checkpoint(tmp, state, keep)


# ---------------------------------------------------------------------------------------------- optimizer
def optimizer_to_files(sd: dict[str, Any]) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """An optimizer ``state_dict()`` split into tensors (safetensors) and JSON-able metadata."""
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for pid, st in sd["state"].items():
        for name, value in st.items():
            if isinstance(value, torch.Tensor):
                tensors[f"state.{pid}.{name}"] = value
            else:
                scalars.setdefault(str(pid), {})[name] = value
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def optimizer_from_files(tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> dict[str, Any]:
    """The inverse of :func:`optimizer_to_files`: the state dict for ``optimizer.load_state_dict``."""
    state: dict[int, dict[str, Any]] = {}
    for key, value in tensors.items():
        _, pid, name = key.split(".", 2)
        state.setdefault(int(pid), {})[name] = value
    for pid, values in meta.get("scalars", {}).items():
        state.setdefault(int(pid), {}).update(values)
    groups = [{k: tuple(v) if k == "betas" else v for k, v in g.items()} for g in meta["param_groups"]]
    return {"state": state, "param_groups": groups}


# ---------------------------------------------------------------------------------------------- RNG
def rng_state(noise: torch.Generator) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """torch, CUDA, numpy, python and the flow-noise generator states, as tensors + JSON."""
    np_kind, np_keys, np_pos, np_has_gauss, np_gauss = np.random.get_state()
    tensors = {
        "torch": torch.get_rng_state(),
        "noise": noise.get_state(),
        "numpy_keys": torch.from_numpy(np.asarray(np_keys, dtype=np.int64)),
    }
    if torch.cuda.is_available():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            tensors[f"cuda.{i}"] = s
    py_version, py_state, py_gauss = random.getstate()
    meta = {
        "numpy": {
            "kind": np_kind,
            "pos": int(np_pos),
            "has_gauss": int(np_has_gauss),
            "gauss": float(np_gauss),
        },
        "python": {"version": py_version, "state": list(py_state), "gauss_next": py_gauss},
    }
    return tensors, meta


def set_rng_state(noise: torch.Generator, tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> None:
    torch.set_rng_state(tensors["torch"])
    noise.set_state(tensors["noise"])
    cuda = sorted((k for k in tensors if k.startswith("cuda.")), key=lambda k: int(k.split(".")[1]))
    if cuda and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([tensors[k] for k in cuda])
    n = meta["numpy"]
    keys = tensors["numpy_keys"].numpy().astype(np.uint32)
    np.random.set_state((n["kind"], keys, n["pos"], n["has_gauss"], n["gauss"]))
    p = meta["python"]
    random.setstate((p["version"], tuple(p["state"]), p["gauss_next"]))


# ---------------------------------------------------------------------------------------------- weights
def trainable_state(model: nn.Module) -> dict[str, torch.Tensor]:
    return {name: p.detach() for name, p in model.named_parameters() if p.requires_grad}


def load_trainable_state(model: nn.Module, tensors: dict[str, torch.Tensor]) -> None:
    params = {name: p for name, p in model.named_parameters() if p.requires_grad}
    if set(params) != set(tensors):
        raise CheckpointError(
            "trainable weights in the checkpoint do not match the model: missing "
            f"{sorted(set(params) - set(tensors))[:5]}, unexpected {sorted(set(tensors) - set(params))[:5]}"
        )
    with torch.no_grad():
        for name, p in params.items():
            p.copy_(tensors[name])


def tensors_sha256(tensors: dict[str, torch.Tensor]) -> str:
    """Digest of named tensors: names and raw bytes, in name order."""
    h = hashlib.sha256()
    for name, t in sorted(tensors.items()):
        h.update(name.encode())
        h.update(t.to("cpu").contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def weights_sha256(model: nn.Module) -> str:
    """Digest of the trainable weights (data-parallel replicas must agree; a resume checks it against
    ``trainable.safetensors``)."""
    return tensors_sha256(trainable_state(model))
