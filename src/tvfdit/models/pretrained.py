"""A policy checkpoint directory: ``config.json``, ``model.safetensors``, ``normalization.json``, the
encoders' configs and tokenizers, and for a deployment checkpoint ``prompts.safetensors``."""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from tvfdit.fsio import partial_path, replace_dir, sweep_leftovers
from tvfdit.models.checkpoint_meta import CHECKPOINT_FORMAT, CHECKPOINT_VERSION, read_checkpoint_meta
from tvfdit.models.prompts import load_prompt_table, save_prompt_table

if TYPE_CHECKING:
    from tvfdit.models.policy import TVFDiTPolicy


def save_policy(
    policy: TVFDiTPolicy, path: str | os.PathLike, deploy_prompts: list[str] | None = None
) -> Path:
    """See :meth:`TVFDiTPolicy.save_pretrained`."""
    from safetensors.torch import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sweep_leftovers(path.parent, path.name)  # the partial folders of killed saves of this checkpoint
    tmp = partial_path(path)
    tmp.mkdir()
    # the SmolVLM2 baseline reads the prompt inside the VLM: it has no text tower apart to drop
    reads_text = policy.encoders.text_tower is not None or not policy.config.encoder.per_frame_features
    try:
        meta = {
            "format": CHECKPOINT_FORMAT,
            "version": CHECKPOINT_VERSION,
            "encoder_weights": policy.config.encoder.weights,
            "policy": policy.config.to_dict(),
            "text_tower": deploy_prompts is None and reads_text,
            **({"recorded_with": policy.recorded_with} if policy.recorded_with else {}),
            **({"robot": policy.robot} if policy.robot else {}),
            **({"trained_prompts": policy.trained_prompts} if policy.trained_prompts else {}),
        }
        (tmp / "config.json").write_text(json.dumps(meta, indent=2))
        norm = {"action": policy.stats, **({"state": policy.state_stats} if policy.state_stats else {})}
        (tmp / "normalization.json").write_text(json.dumps(norm, indent=2))
        state = policy.state_dict(keep_vars=True)
        if not meta["text_tower"]:
            state = _without_text_tower(policy, tmp, deploy_prompts or sorted(policy.prompt_table), state)
        tensors, tied = _untied({k: v.detach() for k, v in state.items()})
        save_file(tensors, str(tmp / "model.safetensors"), metadata=tied or None)
        policy.encoders.save_extras(tmp / "encoders")
        replace_dir(tmp, path)  # fsynced; an old checkpoint is replaced only once this one is whole
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return path


def _without_text_tower(
    policy: TVFDiTPolicy, tmp: Path, prompts: list[str], state: dict[str, torch.Tensor]
) -> dict[str, torch.Tensor]:
    """Write the prompts' text features to ``tmp``; ``state`` without the text tower's tensors."""
    if not policy.config.encoder.per_frame_features:
        raise ValueError(
            "the SmolVLM2 baseline encodes images and prompt jointly: it has no text tower to drop"
        )
    if not prompts:
        raise ValueError("a deployment checkpoint without text tower needs deploy_prompts=[...]")
    save_prompt_table(tmp / "prompts.safetensors", list(prompts), policy.encode_prompts(list(prompts)))
    text = policy.encoders.text_tower
    dropped = (
        {id(p) for p in text.parameters()} | {id(b) for b in text.buffers()} if text is not None else set()
    )
    return {k: v for k, v in state.items() if id(v) not in dropped}


def load_policy(cls: type[TVFDiTPolicy], path: str | os.PathLike, device=None) -> TVFDiTPolicy:
    """See :meth:`TVFDiTPolicy.from_pretrained`."""
    from safetensors.torch import load_model

    path = Path(path)
    meta = read_checkpoint_meta(path)  # the one reader of config.json
    config, text_tower = meta.policy_config, meta.text_tower
    policy = cls(config, _saved_encoders=path / "encoders", _text_tower=text_tower)
    weights = path / "model.safetensors"
    if not weights.is_file():
        raise FileNotFoundError(f"{path}: model.safetensors is missing")
    missing, unexpected = load_model(policy, str(weights), strict=False)
    if missing or unexpected:
        raise ValueError(
            f"{weights}: does not match the architecture in config.json "
            f"(missing {list(missing)[:5]}, unexpected {list(unexpected)[:5]})"
        )
    if not text_tower:
        policy.prompts.table = load_prompt_table(path / "prompts.safetensors")
    policy.recorded_with, policy.trained_prompts = meta.recorded_with, meta.trained_prompts
    policy.robot = meta.robot or {}
    norm_file = path / "normalization.json"
    if norm_file.is_file():
        norm = json.loads(norm_file.read_text())
        policy.stats, policy.state_stats = norm.get("action", {}), norm.get("state", {})
    policy.eval()
    return policy.to(device) if device is not None else policy


def _untied(state: Mapping[str, torch.Tensor]) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """``state`` ready for safetensors, and the names left out: a tensor tied under several names is stored
    once, under the first name in sorted order (as ``safetensors.torch.save_model`` does, so ``load_model``
    restores the tie). Unlike ``save_model`` this accepts tensors that are disjoint views of one buffer (the
    trainer keeps all trainable weights in one, :class:`~tvfdit.train.flat.FlatParameters`)."""
    tensors: dict[str, torch.Tensor] = {}
    tied: dict[str, str] = {}
    first: dict[tuple, str] = {}
    for name in sorted(state):
        t = state[name]
        key = (t.device, t.data_ptr(), t.dtype, tuple(t.shape), t.stride())
        if t.numel() and key in first:
            tied[name] = first[key]
            continue
        first.setdefault(key, name)
        tensors[name] = t.contiguous()
    return tensors, tied
