"""The datasets of a run: one, or several for a multi-task policy, each with its own prompt and cache.

Several datasets train one policy on the union of their frames: each keeps its own prompt mapping
(its tasks -> prompts), its own feature cache and its own validation episodes; the normalisation
statistics are one set over all of their training episodes, since they share one robot and joint
space (datasets whose action or state width or frame rate differ are refused). A micro-batch draws
frames uniformly from the union, so each dataset's share is its share of the training frames.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tvfdit.config import ConfigError

Prompt = str | Mapping[str, str] | None


@dataclass(frozen=True)
class DatasetSpec:
    """One dataset of a run. ``prompt``: None trains on each frame's task, a string replaces every
    task, a mapping rewrites this dataset's tasks (as :class:`~tvfdit.data.windows.SampleConfig`).
    ``cache``: ``"auto"`` (the cache next to the dataset, if built), a cache root, or None (online)."""

    dataset: Any
    prompt: Prompt = None
    cache: str | Path | None = "auto"

    @property
    def name(self) -> str:
        return Path(self.dataset.root).name


def dataset_specs(
    dataset: Any, prompt: Prompt = None, cache: str | Path | None = "auto"
) -> list[DatasetSpec]:
    """The run's datasets: ``dataset`` is one dataset (with ``prompt`` and ``cache``) or a sequence of
    :class:`DatasetSpec` (each with its own prompt and cache; ``prompt``/``cache`` then stay unset)."""
    if not isinstance(dataset, Sequence):
        return [DatasetSpec(dataset, prompt, cache)]
    specs = list(dataset)
    if not specs:
        raise ConfigError("no datasets to train on: pass at least one --dataset")
    if not all(isinstance(s, DatasetSpec) for s in specs):
        raise ConfigError(
            "several datasets go in as a list of tvfdit.train.DatasetSpec(dataset, prompt, cache), "
            f"got {[type(s).__name__ for s in specs]}"
        )
    if prompt is not None or cache != "auto":
        raise ConfigError(
            "with a list of DatasetSpec, give each DatasetSpec its prompt and cache instead of "
            "Trainer(prompt=..., cache=...)"
        )
    roots = [Path(s.dataset.root).resolve() for s in specs]
    twice = sorted({str(r) for r in roots if roots.count(r) > 1})
    if twice:
        raise ConfigError(f"the dataset {twice[0]} is given twice; pass each --dataset once")
    return specs


def check_compatible(specs: Sequence[DatasetSpec], keys: Sequence[str]) -> None:
    """:class:`ConfigError` unless every dataset has the first one's width of each feature of ``keys``
    (action, state) and its frame rate: one policy and one set of statistics cover them all."""
    first = specs[0]
    for spec in specs[1:]:
        for key in keys:
            want, have = _width(first.dataset, key), _width(spec.dataset, key)
            if want is not None and have is not None and want != have:  # a missing one: named later
                raise ConfigError(
                    f"the datasets {first.name} and {spec.name} differ in {key!r}: {want} vs {have} "
                    "dimensions; one policy trains on one joint space, so train them separately"
                )
        want_fps, fps = first.dataset.info.get("fps"), spec.dataset.info.get("fps")
        if want_fps != fps:
            raise ConfigError(
                f"the datasets {first.name} and {spec.name} are recorded at {want_fps} and {fps} fps; an "
                "action chunk would span different times, so resample them to one rate or train separately"
            )


def _width(dataset: Any, key: str) -> tuple[int, ...] | None:
    feature = dataset.features.get(key)
    return None if feature is None else tuple(feature.get("shape") or ())


def shared_record_config(specs: Sequence[DatasetSpec]) -> dict[str, Any]:
    """The ``tvfdit sim record`` settings every dataset shares (what evaluation renders as the
    recording did: cameras, field of view, meshes); settings that differ, as the task, are left out."""
    infos = [getattr(s.dataset, "info", {}) for s in specs]
    configs = [dict(info.get("tvfdit", {}).get("record_config") or {}) for info in infos]
    return {k: v for k, v in configs[0].items() if all(c.get(k, object()) == v for c in configs[1:])}
