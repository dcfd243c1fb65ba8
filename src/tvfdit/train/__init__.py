"""Training: recipes (:mod:`~tvfdit.train.config`), the trainer, EMA, checkpoints, batches.

Imported lazily so that ``tvfdit --help`` does not load torch.
"""

from __future__ import annotations

from tvfdit._lazy import lazy_getattr

_EXPORTS = {
    "TrainConfig": "config",
    "get_train_preset": "config",
    "lr_at": "config",
    "DatasetSpec": "datasets",
    "EMA": "ema",
    "Trainer": "trainer",
    "seeded_policy": "trainer",
}

__all__ = sorted(_EXPORTS)

__getattr__ = lazy_getattr("tvfdit.train", _EXPORTS)
