"""Prompt features: a prompt's frozen text-tower features, cached, or from a deployment checkpoint's table."""

from __future__ import annotations

import json
from collections import OrderedDict
from pathlib import Path
from typing import Any

import torch

from tvfdit.models import inputs


class PromptFeatures:
    """B prompts -> frozen text features (B, L, Dt), each distinct prompt encoded once.

    ``table``: precomputed features of a deployment checkpoint (no text tower). With ``cache_enabled``,
    the ``cache_size`` most recently used of those computed so far are kept (the text tower is frozen:
    they never change; the bound keeps a server fed with ever new prompts from growing without end).
    """

    def __init__(self, encoders: Any) -> None:
        self.encoders = encoders
        self.table: dict[str, torch.Tensor] = {}
        self.cache_enabled = True
        self.cache_size = 64
        self._cache: OrderedDict[tuple[str, torch.device, torch.dtype], torch.Tensor] = OrderedDict()

    def clear_cache(self) -> None:
        self._cache.clear()

    def __call__(self, prompts: list[str], device: torch.device) -> torch.Tensor:
        text_tower = self.encoders.text_tower
        if text_tower is None:
            unknown = sorted({p for p in prompts if p not in self.table})
            if unknown:
                raise inputs.ObservationError(
                    f"prompt(s) {unknown} unknown to this deployment checkpoint, which has no text tower and "
                    f"knows only {sorted(self.table)}; export it again with these prompts "
                    "(save_pretrained(..., deploy_prompts=[...])) or use the full checkpoint"
                )
            return torch.stack([self.table[p] for p in prompts]).to(device)
        if not self.cache_enabled:
            return self.encoders.encode_text(prompts)
        key = lambda p: (p, device, text_tower.dtype)  # noqa: E731
        cache = self._cache
        new = sorted({p for p in prompts if key(p) not in cache})
        found = {p: cache[key(p)] for p in set(prompts) - set(new)}
        if new:
            found.update(zip(new, self.encoders.encode_text(new)))
        for p in dict.fromkeys(prompts):  # least recently used first out, beyond the bound
            cache[key(p)] = found[p]
            cache.move_to_end(key(p))
        while len(cache) > max(self.cache_size, 0):
            cache.popitem(last=False)
        return torch.stack([found[p] for p in prompts])


def save_prompt_table(file: Path, prompts: list[str], feats: torch.Tensor) -> None:
    """``feats`` (K, L, Dt) of ``prompts`` to ``file`` (safetensors, the prompts in its metadata)."""
    from safetensors.torch import save_file

    table = {f"prompt.{i}": f.detach().cpu().contiguous() for i, f in enumerate(feats)}
    save_file(table, str(file), metadata={"prompts": json.dumps(list(prompts))})


def load_prompt_table(file: Path) -> dict[str, torch.Tensor]:
    from safetensors import safe_open

    if not file.is_file():
        raise FileNotFoundError(f"{file.parent}: deployment checkpoint without text tower lacks {file.name}")
    with safe_open(str(file), framework="pt") as f:
        prompts = json.loads(f.metadata()["prompts"])
        return {p: f.get_tensor(f"prompt.{i}") for i, p in enumerate(prompts)}
