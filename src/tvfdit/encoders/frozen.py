"""The one place where encoders are frozen: ``eval()``, no gradients, and they stay that way."""

from __future__ import annotations

import torch
from torch import nn


class FrozenModule(nn.Module):
    """Base of every frozen encoder: always in eval mode, parameters never require gradients.

    ``policy.train()`` does not switch a frozen encoder to training mode; :meth:`freeze` is called by
    the subclass once its modules exist.
    """

    def freeze(self) -> None:
        self.requires_grad_(False)
        super().train(False)

    def train(self, mode: bool = True) -> FrozenModule:
        return super().train(False)

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    @property
    def dtype(self) -> torch.dtype:
        return next(self.parameters()).dtype
