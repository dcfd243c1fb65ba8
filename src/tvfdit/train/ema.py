"""Exponential moving average of the trainable parameters (the weights that are evaluated and deployed).

``shadow <- decay * shadow + (1 - decay) * param`` after every optimizer update, in float32. The shadow
weights live in one contiguous buffer; when the model's parameters do too (:class:`FlatParameters`),
an update is a single ``lerp_`` over it.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch
from torch import nn

from tvfdit.train.flat import FlatParameters


class EMA:
    """EMA of ``model``'s parameters that require grad (the frozen encoders never change)."""

    def __init__(self, model: nn.Module, decay: float, flat: FlatParameters | None = None) -> None:
        if not 0.0 <= decay < 1.0:
            raise ValueError(f"EMA decay={decay} must be in [0, 1)")
        self.decay = decay
        self.num_updates = 0
        named = [(name, p) for name, p in model.named_parameters() if p.requires_grad]
        if flat is not None and [id(p) for _, p in named] != [id(p) for p in flat.params]:
            raise ValueError("EMA: the flat parameters are not the model's trainable parameters in order")
        self._source = flat.data if flat is not None and flat.data.dtype == torch.float32 else None
        self._buffer = torch.cat([p.detach().float().reshape(-1) for _, p in named])
        views = self._buffer.split([p.numel() for _, p in named])
        self.shadow: dict[str, torch.Tensor] = {name: v.view_as(p) for (name, p), v in zip(named, views)}

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        if self._source is not None:  # s + (1 - d) (p - s) over the whole buffer, one kernel
            self._buffer.lerp_(self._source, 1.0 - self.decay)
        else:
            params = dict(model.named_parameters())
            current = [params[name].detach().float() for name in self.shadow]
            torch._foreach_lerp_(list(self.shadow.values()), current, 1.0 - self.decay)
        self.num_updates += 1

    @torch.no_grad()
    def copy_to(self, model: nn.Module) -> None:
        params = dict(model.named_parameters())
        for name, s in self.shadow.items():
            params[name].copy_(s)

    @contextmanager
    def applied(self, model: nn.Module) -> Iterator[nn.Module]:
        """``model`` with the EMA weights inside the block; its own weights are restored afterwards."""
        params = dict(model.named_parameters())
        backup = {name: params[name].detach().clone() for name in self.shadow}
        self.copy_to(model)
        try:
            yield model
        finally:
            with torch.no_grad():
                for name, b in backup.items():
                    params[name].copy_(b)

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Tensors only (safetensors-ready); ``num_updates`` and ``decay`` as 0-d tensors."""
        out = {f"shadow.{k}": v for k, v in self.shadow.items()}
        out["num_updates"] = torch.tensor(self.num_updates, dtype=torch.int64)
        out["decay"] = torch.tensor(self.decay, dtype=torch.float64)
        return out

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        names = {k.removeprefix("shadow.") for k in state if k.startswith("shadow.")}
        if names != set(self.shadow):
            raise ValueError(
                f"EMA state does not match the model: missing {sorted(set(self.shadow) - names)[:5]}, "
                f"unexpected {sorted(names - set(self.shadow))[:5]}"
            )
        for k in self.shadow:
            self.shadow[k].copy_(state[f"shadow.{k}"])
        self.num_updates = int(state["num_updates"])
        self.decay = float(state["decay"])
