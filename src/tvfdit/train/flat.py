"""The trainable parameters as views of one contiguous buffer, their gradients as views of another.

The optimizer update, gradient clipping, zeroing and the EMA then run as one kernel each over the whole
buffer instead of one per tensor. On a 2-core CPU each per-tensor op costs ~15 µs of overhead: for the
``tiny`` policy's 146 tensors the update took ~20 ms of a ~90 ms training step, and ~5 ms flat.

The model keeps its ordinary ``nn.Parameter`` objects (forward, autograd, DDP and saving see no
difference); only their storage moves into the buffer. Checkpoint files keep the per-parameter layout:
:meth:`FlatParameters.per_param_state` / :meth:`FlatParameters.flat_state` convert the optimizer state.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import nn


class FlatParameters:
    """Moves ``params`` (one dtype, one device) into one buffer; :attr:`param` is that buffer as the single
    parameter an optimizer steps, with :attr:`grad` (every parameter's ``.grad`` a view of it) as its
    gradient. Gradients are zeroed in place (:meth:`zero_grad`), never set to ``None``."""

    def __init__(self, params: Sequence[nn.Parameter]) -> None:
        params = list(params)
        if not params:
            raise ValueError("FlatParameters: no parameters to flatten")
        dtypes = {p.dtype for p in params}
        devices = {p.device for p in params}
        if len(dtypes) > 1 or len(devices) > 1:
            raise ValueError(
                f"FlatParameters needs one dtype and one device, got {sorted(map(str, dtypes))} on "
                f"{sorted(map(str, devices))}; cast the model first (the trainer keeps weights in fp32)"
            )
        self.params = params
        self.numels = [p.numel() for p in params]
        total = sum(self.numels)
        data = torch.empty(total, dtype=params[0].dtype, device=params[0].device)
        grad = torch.zeros_like(data)
        self.param = nn.Parameter(data)  # shares the buffer's storage
        self.param.grad = grad
        self._ptrs = []  # where each parameter's weights and gradient must stay
        for p, d, g in zip(params, self.split(data), self.split(grad)):
            d.copy_(p.detach())
            p.data = d
            p.grad = g
            self._ptrs.append((d.data_ptr(), g.data_ptr()))

    @property
    def data(self) -> torch.Tensor:
        return self.param.data

    @property
    def grad(self) -> torch.Tensor:
        assert self.param.grad is not None
        return self.param.grad

    def split(self, flat: torch.Tensor) -> list[torch.Tensor]:
        """Views of ``flat`` (numel of all parameters) shaped like each parameter."""
        return [v.view_as(p) for v, p in zip(flat.split(self.numels), self.params)]

    def zero_grad(self) -> None:
        self.grad.zero_()

    def sync_grads(self) -> None:
        """Make sure every gradient lives in :attr:`grad` before an update.

        Autograd accumulates into an existing ``.grad`` in place, so this normally finds nothing to do;
        a gradient that was replaced (by user code, or by autograd where it could not add in place) is
        copied back into the buffer. A parameter whose storage left the buffer (``.data`` replaced, a
        ``.to()`` with another dtype or device) cannot be repaired and is an error.
        """
        views = None
        for i, (p, (pp, gp)) in enumerate(zip(self.params, self._ptrs)):
            if p.data_ptr() != pp:
                raise RuntimeError(
                    f"FlatParameters: parameter {i} {tuple(p.shape)} no longer lives in the flat buffer "
                    "(its .data was replaced, e.g. by .to() after flattening); move the model before "
                    "flattening it"
                )
            if p.grad is None or p.grad.data_ptr() != gp:
                views = views or self.split(self.grad)
                if p.grad is None:
                    views[i].zero_()
                else:
                    views[i].copy_(p.grad)
                p.grad = views[i]

    def clip_grad_norm_(self, max_norm: float) -> torch.Tensor:
        """``torch.nn.utils.clip_grad_norm_`` on the whole buffer: the total 2-norm (returned, before
        clipping) and gradients scaled by ``min(1, max_norm / (norm + 1e-6))``; no host sync."""
        norm = torch.linalg.vector_norm(self.grad)
        self.grad.mul_(torch.clamp(max_norm / (norm + 1e-6), max=1.0))
        return norm

    # ------------------------------------------------------------------ optimizer state <-> per parameter
    def per_param_state(self, sd: dict[str, Any]) -> dict[str, Any]:
        """An optimizer ``state_dict()`` over :attr:`param` -> the same state per parameter (the layout of
        an optimizer built on the parameters themselves, which the checkpoint files keep)."""
        state: dict[int, dict[str, Any]] = {}
        for name, value in sd["state"].get(0, {}).items():
            full = isinstance(value, torch.Tensor) and value.numel() == self.data.numel()
            parts = self.split(value) if full else [_copy(value) for _ in self.params]  # step: each its own
            for i, part in enumerate(parts):
                state.setdefault(i, {})[name] = part
        (group,) = sd["param_groups"]
        return {"state": state, "param_groups": [{**group, "params": list(range(len(self.params)))}]}

    def flat_state(self, sd: dict[str, Any]) -> dict[str, Any]:
        """The inverse of :meth:`per_param_state`, for ``optimizer.load_state_dict``."""
        if len(sd["param_groups"]) != 1 or len(sd["param_groups"][0]["params"]) != len(self.params):
            sizes = [len(g["params"]) for g in sd["param_groups"]]
            raise ValueError(
                f"optimizer state has parameter groups of sizes {sizes}; this model trains one group of "
                f"{len(self.params)} parameters"
            )
        state: dict[int, dict[str, Any]] = {}
        if sd["state"]:
            if sorted(sd["state"]) != list(range(len(self.params))):
                raise ValueError(
                    f"optimizer state covers {len(sd['state'])} of {len(self.params)} parameters"
                )
            for name in sd["state"][0]:
                parts = [sd["state"][i][name] for i in range(len(self.params))]
                if all(
                    isinstance(t, torch.Tensor) and t.shape == q.shape for t, q in zip(parts, self.params)
                ):
                    state[name] = torch.cat([t.reshape(-1) for t in parts])
                else:  # per-parameter scalars (the step count) are equal for one group
                    if any(not _same(parts[0], t) for t in parts[1:]):
                        raise ValueError(f"optimizer state {name!r} differs between parameters")
                    state[name] = parts[0]
            state = {0: state}  # type: ignore[dict-item]
        group = {**sd["param_groups"][0], "params": [0]}
        return {"state": state, "param_groups": [group]}


def _copy(value: Any) -> Any:
    return value.clone() if isinstance(value, torch.Tensor) else value


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor):
        return bool(torch.equal(a, b))  # False for different shapes too
    return a == b
