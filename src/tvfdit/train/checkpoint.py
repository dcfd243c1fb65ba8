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
leaves the previous checkpoint untouched; a later save removes the stale temporary directory.
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

STEP_PREFIX = "step-"


# ---------------------------------------------------------------------------------------------- files
def write_json(path: Path, data: Any) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(data, indent=2))
    os.replace(tmp, path)


def save_tensors(path: Path, tensors: dict[str, torch.Tensor]) -> None:
    from safetensors.torch import save_file

    save_file({k: v.detach().to("cpu").contiguous() for k, v in tensors.items()}, str(path))


def load_tensors(path: Path) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    if not path.is_file():
        raise FileNotFoundError(f"checkpoint file {path} is missing; the checkpoint is incomplete")
    return load_file(str(path))


def step_dir_name(step: int) -> str:
    return f"{STEP_PREFIX}{step:09d}"


def list_checkpoints(root: Path) -> list[Path]:
    """Complete checkpoints under ``root``, oldest first (temporary directories are ignored)."""
    if not root.is_dir():
        return []
    dirs = [d for d in root.iterdir() if d.name.startswith(STEP_PREFIX) and (d / "state.json").is_file()]
    return sorted(dirs, key=lambda d: int(d.name.removeprefix(STEP_PREFIX)))


def latest_checkpoint(root: Path) -> Path | None:
    found = list_checkpoints(root)
    return found[-1] if found else None


def begin_checkpoint(root: Path, step: int) -> Path:
    """A fresh temporary directory for the checkpoint of ``step`` (stale ones are removed)."""
    root.mkdir(parents=True, exist_ok=True)
    for stale in root.glob(f".tmp-{STEP_PREFIX}*"):
        shutil.rmtree(stale, ignore_errors=True)
    tmp = root / f".tmp-{step_dir_name(step)}"
    tmp.mkdir()
    return tmp


def commit_checkpoint(tmp: Path, state: dict[str, Any], keep: int) -> Path:
    """Write ``state.json`` last, rename ``tmp`` into place, drop all but the newest ``keep``."""
    write_json(tmp / "state.json", state)
    final = tmp.parent / tmp.name.removeprefix(".tmp-")
    if final.exists():  # re-saving the same step: move the old one aside only once the new one is complete
        old = final.with_name(f".old-{final.name}")
        os.replace(final, old)
        os.replace(tmp, final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, final)
    for old in list_checkpoints(final.parent)[:-keep]:
        shutil.rmtree(old, ignore_errors=True)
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
        raise ValueError(
            "trainable weights in the checkpoint do not match the model: missing "
            f"{sorted(set(params) - set(tensors))[:5]}, unexpected {sorted(set(tensors) - set(params))[:5]}"
        )
    with torch.no_grad():
        for name, p in params.items():
            p.copy_(tensors[name])


def weights_sha256(model: nn.Module) -> str:
    """Digest of the trainable weights (to check that data-parallel replicas are identical)."""
    h = hashlib.sha256()
    for name, t in sorted(trainable_state(model).items()):
        h.update(name.encode())
        h.update(t.to("cpu").contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()
