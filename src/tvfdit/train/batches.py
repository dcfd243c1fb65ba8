"""Batches for the trainer: the resumable sampler, train/val datasets (online or cached) of one or
several datasets, loaders.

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
from tvfdit.train.datasets import DatasetSpec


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
class DataPart:
    """One dataset's samples in the run: its training and validation episodes, online or cached."""

    spec: DatasetSpec
    sample_config: SampleConfig
    train: torch.utils.data.Dataset
    val: torch.utils.data.Dataset | None
    train_episodes: list[int]
    val_episodes: list[int]
    cache: FeatureCache | None
    prompts: list[str]  # the distinct prompts of its training samples


@dataclass
class DataSplit:
    """The samples of the run: every dataset's part and their union (in dataset order), training
    and validation."""

    parts: list[DataPart]
    train: torch.utils.data.Dataset
    val: torch.utils.data.Dataset | None

    @property
    def sample_config(self) -> SampleConfig:
        return self.parts[0].sample_config

    @property
    def prompts(self) -> list[str]:
        """The distinct prompts of the training samples of every dataset, sorted."""
        return sorted({p for part in self.parts for p in part.prompts})

    @property
    def mode(self) -> str:
        return "cached" if self.parts[0].cache is not None else "online"


def build_split(
    specs: Sequence[DatasetSpec],
    policy: Any,
    val_fraction: float,
    seed: int,
    log: Any = print,
    cameras: Mapping[str, str] | Sequence[tuple[str, str]] | None = None,
) -> DataSplit:
    """Train/val samples of every dataset, split by episode within each one (every dataset is
    validated), with each dataset's prompt and cache. ``cameras``: policy camera -> dataset key (None:
    the ALOHA keys), the same for every dataset."""
    parts = [_build_part(spec, policy, val_fraction, seed, log, cameras) for spec in specs]
    cached = [p.spec.name for p in parts if p.cache is not None]
    if cached and len(cached) < len(parts):
        online = [p.spec.name for p in parts if p.cache is None]
        raise ConfigError(
            f"the datasets {cached} have a feature cache and {online} do not; build theirs with "
            "`tvfdit cache --dataset ...` (same preset, weights and seed) or train them all online with --no-cache"
        )
    vals = [p.val for p in parts if p.val is not None]
    return DataSplit(parts, _union([p.train for p in parts]), _union(vals) if vals else None)


def _union(datasets: list[torch.utils.data.Dataset]) -> torch.utils.data.Dataset:
    """One dataset as itself; several concatenated (index ``i`` of the second follows the first's)."""
    return datasets[0] if len(datasets) == 1 else torch.utils.data.ConcatDataset(datasets)


def _build_part(
    spec: DatasetSpec, policy: Any, val_fraction: float, seed: int, log: Any, cameras: Any
) -> DataPart:
    dataset = spec.dataset
    train_eps, val_eps = split_episodes(dataset.episode_indices, val_fraction, seed)
    scfg = SampleConfig.from_policy(
        policy.config, prompt=spec.prompt, **({"cameras": cameras} if cameras else {})
    )
    train = TrainingSamples(dataset, scfg, train_eps, load_images=True)
    val = TrainingSamples(dataset, scfg, val_eps, load_images=True) if val_eps else None
    feature_cache = _open_cache(
        dataset, policy, spec.cache, TrainingSamples(dataset, scfg, load_images=False), log
    )
    prompts = train.prompts_used
    if feature_cache is None:
        return DataPart(spec, scfg, train, val, train_eps, val_eps, None, prompts)
    wrap = lambda s: CachedSamples(s, feature_cache) if s is not None else None  # noqa: E731
    return DataPart(spec, scfg, wrap(train), wrap(val), train_eps, val_eps, feature_cache, prompts)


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
