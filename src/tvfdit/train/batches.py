"""Batches for the trainer: the resumable sampler, train/val datasets (online or cached), loaders.

The sampler is a pure function of (seed, step): micro-batch ``k`` of the run takes positions
``[k*G, (k+1)*G)`` of epoch ``e``'s permutation (G = batch_size x processes, one permutation per
epoch, ``numpy.random.default_rng((seed, e))``), and process ``r`` takes every r-th of them. Resuming
at step ``k`` therefore continues with exactly the batches an uninterrupted run would have seen.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from tvfdit.config import ConfigError
from tvfdit.data.feature_cache import CachedSamples, FeatureCache, default_cache_root
from tvfdit.data.windows import SampleConfig, TrainingSamples, split_episodes


class ResumableBatchSampler:
    """Index batches of one process, from micro-batch ``start`` on, forever (epochs roll over)."""

    def __init__(
        self, n: int, batch_size: int, seed: int, rank: int = 0, world: int = 1, start: int = 0
    ) -> None:
        self.n, self.batch_size, self.seed = n, batch_size, seed
        self.rank, self.world, self.start = rank, world, start
        self.global_batch = batch_size * world
        if n < self.global_batch:
            raise ConfigError(
                f"the training split has {n} samples, fewer than one micro-batch of {batch_size} x {world} "
                "processes; use a smaller --batch-size or more episodes"
            )
        self.per_epoch = n // self.global_batch  # the incomplete tail of each permutation is dropped
        self._perm: tuple[int, np.ndarray] | None = None

    def position(self, step: int) -> dict[str, int]:
        """Where micro-batch ``step`` lies: epoch and offset into that epoch's permutation."""
        return {"epoch": step // self.per_epoch, "offset": (step % self.per_epoch) * self.global_batch}

    def permutation(self, epoch: int) -> np.ndarray:
        if self._perm is None or self._perm[0] != epoch:
            self._perm = (epoch, np.random.default_rng((self.seed, epoch)).permutation(self.n))
        return self._perm[1]

    def batch(self, step: int) -> list[int]:
        pos = self.position(step)
        block = self.permutation(pos["epoch"])[pos["offset"] : pos["offset"] + self.global_batch]
        return block[self.rank :: self.world].tolist()

    def __iter__(self) -> Iterator[list[int]]:
        step = self.start
        while True:
            yield self.batch(step)
            step += 1


@dataclass
class DataSplit:
    """The samples of the run: training and validation splits, online (images) or cached features."""

    train: torch.utils.data.Dataset
    val: torch.utils.data.Dataset | None
    train_episodes: list[int]
    val_episodes: list[int]
    sample_config: SampleConfig
    cache: FeatureCache | None
    prompts: list[str]  # the distinct prompts of the training samples

    @property
    def mode(self) -> str:
        return "cached" if self.cache is not None else "online"


def build_split(
    dataset: Any,
    policy: Any,
    val_fraction: float,
    seed: int,
    prompt: str | Mapping[str, str] | None = None,
    cache: str | Path | None = "auto",
    log: Any = print,
    cameras: Mapping[str, str] | Sequence[tuple[str, str]] | None = None,
) -> DataSplit:
    """Train/val samples by episode; with ``cache`` ("auto": next to the dataset, a path, or None).
    ``cameras``: policy camera -> dataset key (None: the ALOHA keys)."""
    cfg = policy.config
    train_eps, val_eps = split_episodes(dataset.episode_indices, val_fraction, seed)
    scfg = SampleConfig.from_policy(cfg, prompt=prompt, **({"cameras": cameras} if cameras else {}))
    train = TrainingSamples(dataset, scfg, train_eps, load_images=True)
    val = TrainingSamples(dataset, scfg, val_eps, load_images=True) if val_eps else None
    feature_cache = _open_cache(
        dataset, policy, cache, TrainingSamples(dataset, scfg, load_images=False), log
    )
    prompts = train.prompts_used
    if feature_cache is None:
        return DataSplit(train, val, train_eps, val_eps, scfg, None, prompts)
    wrap = lambda s: CachedSamples(s, feature_cache) if s is not None else None  # noqa: E731
    return DataSplit(wrap(train), wrap(val), train_eps, val_eps, scfg, feature_cache, prompts)


def _open_cache(dataset: Any, policy: Any, cache: str | Path | None, samples: TrainingSamples, log: Any):
    if cache is None:
        return None
    cfg = policy.config
    if not cfg.encoder.per_frame_features:
        if cache != "auto":
            raise ConfigError(
                "the SmolVLM2 baseline encodes images and prompt jointly, so it cannot train on a feature "
                "cache; drop --cache (it trains online)"
            )
        return None
    root = default_cache_root(dataset.root) if cache == "auto" else Path(cache)
    if cache == "auto" and not root.exists():
        log(
            f"no feature cache at {root}: training online (build one with `tvfdit cache` for faster training)"
        )
        return None
    opened = FeatureCache.open(root, policy.encoders, cfg, samples)
    log(f"training on the feature cache {opened.dir}")
    return opened


def val_subset(n: int, max_samples: int) -> list[int]:
    """A fixed, evenly spaced subset of ``n`` validation samples (the same at every evaluation)."""
    if n <= max_samples:
        return list(range(n))
    return sorted(set(np.linspace(0, n - 1, max_samples).round().astype(int).tolist()))


def to_device(batch: Any, device: torch.device) -> Any:
    """Move every tensor of a (nested) batch to ``device``."""
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, Mapping):
        return {k: to_device(v, device) for k, v in batch.items()}
    return batch
