"""Training: recipes (:mod:`~tvfdit.train.config`), the trainer, EMA, checkpoints, batches.

Imported lazily so that ``tvfdit --help`` does not load torch.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "TrainConfig": "config",
    "get_train_preset": "config",
    "lr_at": "config",
    "EMA": "ema",
    "Trainer": "trainer",
    "seeded_policy": "trainer",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"tvfdit.train.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'tvfdit.train' has no attribute {name!r}")
