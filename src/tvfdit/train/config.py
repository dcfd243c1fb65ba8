"""Training recipes: :class:`TrainConfig` and its presets (``paper``, ``tiny``).

Step counts are in micro-batches ("iterations", as the paper counts them); the optimizer steps once
every ``grad_accum`` micro-batches, and ``warmup`` counts optimizer updates.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

from tvfdit.config import ConfigError, _from_dict, check, check_choice, did_you_mean

Schedule = Literal["constant", "cosine"]
Precision = Literal["auto", "fp32", "bf16"]


@dataclass(frozen=True)
class TrainConfig:
    """One training run. ``batch_size`` is per process; with N processes a micro-batch is N x batch_size."""

    name: str = "paper"
    steps: int = 400_000
    batch_size: int = 16
    grad_accum: int = 8
    lr: float = 1e-4
    weight_decay: float = 1e-8
    betas: tuple[float, float] = (0.9, 0.999)
    grad_clip: float = 1.0
    ema_decay: float = 0.999
    warmup: int = 0
    schedule: Schedule = "constant"
    min_lr_ratio: float = 0.0
    precision: Precision = "auto"
    compile: bool = False  # torch.compile the training forward/backward (the first steps compile)
    seed: int = 0
    val_fraction: float = 0.1
    val_every: int = 4_000
    val_samples: int = 256
    log_every: int = 50
    checkpoint_every: int = 20_000
    keep_checkpoints: int = 3
    num_workers: int = 4

    def __post_init__(self) -> None:
        if isinstance(self.betas, list):
            object.__setattr__(self, "betas", tuple(self.betas))
        for name in ("steps", "batch_size", "grad_accum", "log_every", "keep_checkpoints", "val_samples"):
            check(getattr(self, name) >= 1, f"TrainConfig.{name}={getattr(self, name)} must be >= 1")
        for name in ("warmup", "val_every", "checkpoint_every", "num_workers"):
            check(getattr(self, name) >= 0, f"TrainConfig.{name}={getattr(self, name)} must be >= 0")
        check(
            self.steps % self.grad_accum == 0,
            f"TrainConfig.steps={self.steps} must be a multiple of grad_accum={self.grad_accum} "
            "(steps count micro-batches; the last optimizer update would be partial)",
        )
        check(
            self.checkpoint_every % self.grad_accum == 0,
            f"TrainConfig.checkpoint_every={self.checkpoint_every} must be a multiple of grad_accum="
            f"{self.grad_accum}: checkpoints are taken between optimizer updates",
        )
        check(self.lr > 0, f"TrainConfig.lr={self.lr} must be > 0")
        check(self.weight_decay >= 0, f"TrainConfig.weight_decay={self.weight_decay} must be >= 0")
        check(len(self.betas) == 2 and all(0 <= b < 1 for b in self.betas), f"TrainConfig.betas={self.betas}")
        check(self.grad_clip > 0, f"TrainConfig.grad_clip={self.grad_clip} must be > 0")
        check(0 <= self.ema_decay < 1, f"TrainConfig.ema_decay={self.ema_decay} must be in [0, 1)")
        check(0 <= self.min_lr_ratio <= 1, f"TrainConfig.min_lr_ratio={self.min_lr_ratio} must be in [0, 1]")
        check(0 <= self.val_fraction < 1, f"TrainConfig.val_fraction={self.val_fraction} must be in [0, 1)")
        check_choice("TrainConfig.schedule", self.schedule, ("constant", "cosine"))
        check_choice("TrainConfig.precision", self.precision, ("auto", "fp32", "bf16"))

    @property
    def updates(self) -> int:
        """Optimizer updates of the whole run."""
        return self.steps // self.grad_accum

    def replace(self, **changes: Any) -> TrainConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        """The inverse of :meth:`to_dict` (the one mechanism of every config: unknown keys are errors)."""
        return _from_dict(cls, data)


def _paper() -> TrainConfig:
    """The paper's recipe: micro-batch 16 x 8 accumulation, AdamW 1e-4, EMA 0.999, 400k iterations."""
    return TrainConfig(name="paper")


def _tiny() -> TrainConfig:
    """A few hundred CPU steps on the ``tiny`` policy: small batches, faster EMA, short warm-up."""
    return TrainConfig(
        name="tiny",
        steps=300,
        batch_size=8,
        grad_accum=1,
        lr=1e-3,
        ema_decay=0.95,
        warmup=10,
        schedule="cosine",
        min_lr_ratio=0.1,
        val_every=50,
        val_samples=64,
        log_every=10,
        checkpoint_every=100,
        keep_checkpoints=2,
        num_workers=0,
    )


TRAIN_PRESETS: dict[str, Callable[[], TrainConfig]] = {
    "paper": _paper,
    "tiny": _tiny,
    "tiny-demo": _tiny,
    "smolvlm2-tiny": _tiny,
    "dinov3-smollm2-tiny": _tiny,
}


def get_train_preset(name: str) -> TrainConfig:
    """The recipe ``name``; a policy preset without its own recipe (the baselines) uses ``paper``."""
    if name in TRAIN_PRESETS:
        return TRAIN_PRESETS[name]()
    from tvfdit.config import PRESETS

    if name in PRESETS:
        return dataclasses.replace(_paper(), name=name)
    raise ConfigError(
        f"unknown training recipe {name!r}; known: {list(TRAIN_PRESETS)}.{did_you_mean(name, TRAIN_PRESETS)}"
    )


def lr_at(update: int, cfg: TrainConfig) -> float:
    """Learning rate for optimizer update ``update`` (0-based): linear warm-up, then constant or cosine."""
    if cfg.warmup and update < cfg.warmup:
        return cfg.lr * (update + 1) / cfg.warmup
    if cfg.schedule == "constant":
        return cfg.lr
    import math

    span = max(cfg.updates - cfg.warmup, 1)
    progress = min((update - cfg.warmup) / span, 1.0)
    floor = cfg.lr * cfg.min_lr_ratio
    return floor + (cfg.lr - floor) * 0.5 * (1 + math.cos(math.pi * progress))
