"""What a training checkpoint holds of the trainer, beyond the generic files of
:mod:`~tvfdit.train.checkpoint`: the settings a resume must find unchanged, the weights, EMA and
optimizer files of the main process and the RNG files of every process, and reading them back."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from tvfdit.config import ConfigError
from tvfdit.train import checkpoint as ckpt


def run_settings(cfg: Any, policy_config: Any, prompt: Any, cameras: Any, signature: Any) -> dict[str, Any]:
    """What a resume must find unchanged in ``state.json`` (``train_config.steps`` excepted)."""
    return {
        "train_config": cfg.to_dict(),
        "policy_config": policy_config.to_dict(),
        "prompt": prompt,
        "cameras": [list(pair) for pair in cameras],
        "dataset_signature": signature,
    }


def write_rng_files(tmp: Path, rank: int, noise: torch.Generator, policy: Any) -> None:
    """This process's RNG states and the digest of its trainable weights (``rng_rank{rank}.*``)."""
    tensors, meta = ckpt.rng_state(noise)
    meta["weights_sha256"] = ckpt.weights_sha256(policy)
    ckpt.save_tensors(tmp / f"rng_rank{rank}.safetensors", tensors)
    ckpt.write_json(tmp / f"rng_rank{rank}.json", meta)


def check_replicas(tmp: Path, num_processes: int, step: int) -> None:
    """RuntimeError unless every process saved the same weights (their digests in ``rng_rank*.json``)."""
    digests = {json.loads((tmp / f"rng_rank{r}.json").read_text())["weights_sha256"]
               for r in range(num_processes)}  # fmt: skip
    if len(digests) != 1:
        raise RuntimeError(f"data-parallel replicas diverged at step {step}: weight digests {digests}")


def write_main_files(tmp: Path, policy: Any, ema: Any, flat: Any, optimizer: Any) -> None:
    """The main process's files: the EMA policy, the raw trainable weights, the EMA, the optimizer."""
    with ema.applied(policy):
        policy.save_pretrained(tmp / "policy")
    ckpt.save_tensors(tmp / "trainable.safetensors", ckpt.trainable_state(policy))
    ckpt.save_tensors(tmp / "ema.safetensors", ema.state_dict())
    tensors, meta = ckpt.optimizer_to_files(flat.per_param_state(optimizer.state_dict()))
    ckpt.save_tensors(tmp / "optimizer.safetensors", tensors)
    ckpt.write_json(tmp / "optimizer.json", meta)


def read_files(path: Path, rank: int, ema: Any, flat: Any, optimizer: Any, noise: torch.Generator) -> None:
    """Load the EMA, the optimizer and this process's RNG states from the checkpoint ``path``."""
    ema.load_state_dict(ckpt.load_tensors(path / "ema.safetensors"))
    meta = ckpt.read_json(path / "optimizer.json")
    sd = ckpt.optimizer_from_files(ckpt.load_tensors(path / "optimizer.safetensors"), meta)
    optimizer.load_state_dict(flat.flat_state(sd))
    rng_meta = ckpt.read_json(path / f"rng_rank{rank}.json")
    ckpt.set_rng_state(noise, ckpt.load_tensors(path / f"rng_rank{rank}.safetensors"), rng_meta)


def check_counts(state: dict[str, Any], num_processes: int, train_samples: int) -> None:
    """What the settings check cannot see before the data is split: processes and sample count."""
    if state["world_size"] != num_processes:
        raise ConfigError(
            f"--resume: the checkpoint was written by {state['world_size']} processes, this run has "
            f"{num_processes}; the data order would change. Launch the same number of processes"
        )
    if state["sampler"]["n"] != train_samples:
        raise ConfigError(
            f"--resume: the training split had {state['sampler']['n']} samples, now {train_samples}; "
            "the dataset changed"
        )
