"""What may start or continue a run directory: a fresh run needs an empty one (or ``overwrite``), a
resume needs the same settings and the same data as the run it continues.

A run writes only :data:`RUN_OUTPUTS` into its directory; ``overwrite`` deletes those and refuses a
directory that holds anything else. A resume compares the policy config, the training recipe (all but
``steps``), the prompt, the camera mapping and the content signature of each dataset (in order) with
the checkpoint's ``state.json`` and names every field that differs.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path
from typing import Any

from tvfdit.config import ConfigError
from tvfdit.data.feature_cache import sample_sha256

# what a training run writes into its directory
RUN_OUTPUTS = ("checkpoints", "metrics.jsonl", "tensorboard", "policy", "options.toml")
_CHECKPOINT_ENTRIES = ("step-", ".tmp-step-", ".step-")  # .step-N.old-X: one being replaced
_FRESH = (
    "Resume with the run's options (only --steps may change), or start afresh: --overwrite (deletes the "
    "run) or another --out"
)


def check_run_dir(run_dir: Path, *, resume: bool, overwrite: bool) -> list[Path]:
    """:class:`ConfigError` unless ``run_dir`` may take this run; the old run's entries ``overwrite``
    is to delete (:func:`clear_run_dir`, called once the new run is set up)."""
    if resume and overwrite:
        raise ConfigError("--resume continues the run in --out and --overwrite deletes it: pass one of them")
    if run_dir.exists() and not run_dir.is_dir():
        raise ConfigError(f"run directory {run_dir} is a file; choose another --out")
    if resume or not run_dir.is_dir():
        return []
    entries = sorted(run_dir.iterdir())
    if not entries:
        return []
    if not overwrite:
        raise ConfigError(
            f"run directory {run_dir} is not empty (it holds {[p.name for p in entries]}); continue that run "
            "with --resume, delete it and start afresh with --overwrite, or choose another --out"
        )
    foreign = [p.name for p in entries if p.name not in RUN_OUTPUTS]
    checkpoints = run_dir / "checkpoints"
    if checkpoints.is_dir():
        foreign += [
            f"checkpoints/{p.name}" for p in sorted(checkpoints.iterdir())
            if not p.name.startswith(_CHECKPOINT_ENTRIES)
        ]  # fmt: skip
    if foreign:
        raise ConfigError(
            f"--overwrite deletes only what a training run writes ({list(RUN_OUTPUTS)}), but {run_dir} also "
            f"holds {foreign}: is it a run directory? Move those away or choose another --out"
        )
    return entries


def clear_run_dir(entries: list[Path]) -> None:
    """Delete the old run's entries found by :func:`check_run_dir` (a symlink itself, not its target)."""
    for path in entries:
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        elif path.exists() or path.is_symlink():
            path.unlink()


# ---------------------------------------------------------------------------------------------- dataset
def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            h.update(chunk)
    return h.hexdigest()


def dataset_signature(dataset: Any) -> dict[str, Any]:
    """What a resume checks the data against: SHA-256 of every ``meta/`` and data (parquet) file, and
    each video file's size and :func:`~tvfdit.data.feature_cache.sample_sha256` (its first and last
    64 KiB). Paths are relative to the dataset
    root, so a moved or copied dataset still matches; a changed action, episode or re-encoded video
    does not."""
    root = Path(dataset.root)
    meta = sorted(p for p in (root / "meta").rglob("*") if p.is_file())
    data = sorted({Path(e.data_file) for e in dataset.episodes.values()})
    videos = sorted({Path(v.path) for e in dataset.episodes.values() for v in e.videos.values()})
    return {
        "meta": {_relative(p, root): _sha256(p) for p in meta},
        "data": {_relative(p, root): _sha256(p) for p in data},
        "videos": {_relative(p, root): [p.stat().st_size, sample_sha256(p)] for p in videos},
    }


def datasets_signature(datasets: list[Any]) -> dict[str, Any] | list[dict[str, Any]]:
    """The run's signature: one dataset's :func:`dataset_signature`, or the list of several, in order."""
    signatures = [dataset_signature(d) for d in datasets]
    return signatures[0] if len(signatures) == 1 else signatures


def _relative(path: Path, root: Path) -> str:
    """``path`` under ``root``, symlinks not followed (a hub snapshot's files link to its blob store)."""
    try:
        return path.relative_to(root).as_posix()
    except ValueError:
        return path.as_posix()


# ---------------------------------------------------------------------------------------------- resume
def diff(saved: Any, now: Any, prefix: str = "") -> list[str]:
    """``'key: run X, now Y'`` for every leaf where two JSON-like values differ."""
    if isinstance(saved, dict) and isinstance(now, dict):
        out: list[str] = []
        for k in [*saved, *(k for k in now if k not in saved)]:
            out += diff(saved.get(k), now.get(k), f"{prefix}{k}.")
        return out
    return [] if saved == now else [f"{prefix.rstrip('.')}: run {_short(saved)}, now {_short(now)}"]


def _short(v: Any, limit: int = 80) -> str:
    s = json.dumps(v)
    return s if len(s) <= limit else s[: limit - 3] + "..."


def _jsonable(v: Any) -> Any:
    """As ``state.json`` holds it (tuples -> lists)."""
    return json.loads(json.dumps(v))


def _dataset_changes(saved: dict[str, Any], now: dict[str, Any]) -> list[str]:
    """``['dataset: changed a, b and 3 more; missing c']`` naming files, not their hashes."""
    files = lambda sig: {f: v for part in sig.values() for f, v in part.items()}  # noqa: E731
    a, b = files(saved), files(now)
    groups = (
        ("changed", sorted(f for f in a.keys() & b.keys() if a[f] != b[f])),
        ("missing", sorted(a.keys() - b.keys())),
        ("new", sorted(b.keys() - a.keys())),
    )
    parts = [
        f"{label} {', '.join(names[:3])}" + (f" and {len(names) - 3} more" if len(names) > 3 else "")
        for label, names in groups if names
    ]  # fmt: skip
    return [f"dataset: its files are not the run's ({'; '.join(parts)})"] if parts else []


def _signature_changes(saved: Any, now: Any, roots: Any) -> list[str]:
    """What differs between the run's datasets and these: their number, or the files of one of them
    (``roots``: the run's dataset paths, to name them)."""
    runs, nows = (v if isinstance(v, list) else [v] for v in (saved, now))
    roots = roots if isinstance(roots, list) else [roots]
    if len(runs) != len(nows):
        names = ", ".join(str(r) for r in roots)
        return [
            f"datasets: the run trained on {len(runs)} ({names}), this one on {len(nows)}; pass the run's "
            "--dataset options, in its order"
        ]
    if len(runs) == 1:
        return _dataset_changes(runs[0], nows[0])
    out = []
    for i, (a, b) in enumerate(zip(runs, nows, strict=True)):
        name = roots[i] if i < len(roots) else "?"
        out += [
            c.replace("dataset:", f"dataset {i + 1} (the run's {name}):", 1) for c in _dataset_changes(a, b)
        ]
    return out


def resume_differences(state: dict[str, Any], now: dict[str, Any]) -> list[str]:
    """The fields of ``now`` (train_config, policy_config, prompt, cameras, dataset_signature) that differ
    from the checkpoint's ``state`` (one it does not record differs too). ``steps`` may change."""
    out: list[str] = []
    for key, value in now.items():
        if key not in state:
            out.append(f"{key}: the run's checkpoint does not record it")
            continue
        saved, value = _jsonable(state[key]), _jsonable(value)
        if key == "train_config":
            saved, value = {**saved, "steps": None}, {**value, "steps": None}
        if key == "dataset_signature":
            out += _signature_changes(saved, value, state.get("dataset"))
            continue
        if isinstance(saved, dict) and isinstance(value, dict):
            out += diff(saved, value, f"{key}.")
        elif saved != value:
            out.append(f"{key}: run {_short(saved)}, now {_short(value)}")
    return [d.replace("policy_config.name:", "preset (policy_config.name):") for d in out]


def check_resumable(run_dir: Path, checkpoint: Path, state: dict[str, Any], now: dict[str, Any]) -> None:
    """:class:`ConfigError` naming every setting (old vs new value) that differs from the run's."""
    differences = resume_differences(state, now)
    if differences:
        raise ConfigError(
            f"--resume: the run in {run_dir} (checkpoint {checkpoint.name}) differs from this one: "
            f"{'; '.join(differences)}. {_FRESH}"
        )
