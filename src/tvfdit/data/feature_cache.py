"""Frozen-feature cache: the frozen encoders' tokens of a dataset, computed once and memory-mapped.

The encoders never train, so their output for a frame never changes. The cache stores, under
``ROOT/<key>/`` where ``key`` is a hash of the :func:`encoder_fingerprint`::

    fingerprint.json                      # encoder config, weight hash, resolution, format version
    dataset.json                          # which dataset (meta/info.json hash, episode lengths,
                                          #   size, mtime and sampled hash of every data/video file)
    vision/<camera key>/episode_000007.npy  # (frames, P, Dv) float16, one unit per (episode, camera)
    text/<sha1 of prompt>.npy             # (L, Dt) float16, one per prompt (after prompt overrides)

A changed encoder (other weights, config or resolution) has another key, so it can never read a
stale cache: :meth:`FeatureCache.open` raises :class:`CacheMismatchError` naming what differs. A
changed dataset (a video re-encoded or swapped, a data file rewritten) is refused the same way.
Every unit is written to a temporary file and renamed when complete, so an interrupted build
leaves only finished units behind and a rerun computes just the missing ones (and removes the
temporary files a killed build left, :func:`tvfdit.fsio.sweep_leftovers`). :meth:`FeatureCache.open`
checks every file's size against its shape, so a truncated or over-long one fails there, by name
(:class:`CacheDamagedError`), not at its first read.
"""

from __future__ import annotations

import copy
import hashlib
import io
import json
import math
import os
import shutil
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from tvfdit.data.windows import TrainingSamples, resize_images
from tvfdit.fsio import atomic_file, atomic_write, sweep_leftovers, write_json

CACHE_FORMAT = "tvfdit-feature-cache"
CACHE_VERSION = 1
CACHE_DTYPE = np.float16
SAMPLE_BYTES = 64 * 1024  # a file's signature hashes its first and last SAMPLE_BYTES (headers, index)


class CacheMismatchError(ValueError):
    """The cache was built for other encoders or another dataset than the ones in use."""


class CacheIncompleteError(FileNotFoundError):
    """The cache lacks units (episode, camera) or prompts that training needs."""


class CacheDamagedError(ValueError):
    """A cache file is not the ``.npy`` it should be (truncated, over-long, another shape)."""


# ---------------------------------------------------------------------------------------------- keys
def weights_digest(module: torch.nn.Module) -> str:
    """sha256 over every tensor of ``module.state_dict()`` (name, dtype, shape, bytes), in name order."""
    h = hashlib.sha256()
    for name, t in sorted(module.state_dict().items()):
        t = t.detach().to("cpu").contiguous()
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def resolve_compute_dtype(encoders: Any, compute_dtype: str = "auto") -> torch.dtype:
    """The dtype the encoders run in while caching: ``auto`` is the deployment rule of the
    :class:`~tvfdit.models.inference.InferenceEngine` (bf16 on CUDA and on CPUs with bf16 matrix
    units, else fp32), so the policy trains on features computed as they are at deployment."""
    from tvfdit.hardware import resolve_dtype

    return resolve_dtype(compute_dtype, next(encoders.parameters()).device)


def encoder_fingerprint(encoders: Any, policy_config: Any, compute_dtype: str = "auto") -> dict[str, Any]:
    """Everything the cached tokens depend on: encoder config, weights, compute dtype, input resolution,
    format."""
    if not policy_config.encoder.per_frame_features:
        raise ValueError(
            "the SmolVLM2 baseline encodes images and prompt jointly, so its features cannot be cached "
            "per frame; train it online (tvfdit train without --cache)"
        )
    fp = {
        "format": CACHE_FORMAT,
        "version": CACHE_VERSION,
        "dtype": np.dtype(CACHE_DTYPE).name,
        "encoder": asdict(policy_config.encoder),
        "image_size": list(policy_config.image_size),
        "weights_sha256": weights_digest(encoders),
        "compute_dtype": str(resolve_compute_dtype(encoders, compute_dtype)).replace("torch.", ""),
        "vision_dim": int(encoders.vision_dim),
        "num_patches": int(encoders.num_patches),
        "text_dim": int(encoders.text_dim),
        "text_length": int(encoders.text_length),
        "preprocessing": encoders.preprocessing_signature(),  # image transforms, text function
    }
    return json.loads(json.dumps(fp))  # tuples -> lists, as read back from fingerprint.json


def fingerprint_key(fingerprint: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(fingerprint, sort_keys=True).encode()).hexdigest()[:16]


def default_cache_root(dataset_root: str | os.PathLike) -> Path:
    """Where ``tvfdit cache`` writes and ``tvfdit train`` looks by default: next to the dataset."""
    root = Path(dataset_root).resolve()
    return root.parent / f"{root.name}.tvfdit-cache"


def sample_sha256(path: Path) -> str:
    """sha256 of the first and last :data:`SAMPLE_BYTES` of ``path`` (all of a small file): a
    re-encoded or swapped video changes its header and index (an MP4's moov sits at one end), a
    rewritten parquet file its footer."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        h.update(f.read(SAMPLE_BYTES))
        size = f.seek(0, 2)
        if size > SAMPLE_BYTES:
            f.seek(max(SAMPLE_BYTES, size - SAMPLE_BYTES))
            h.update(f.read())
    return h.hexdigest()


def file_signature(path: Path) -> dict[str, Any]:
    """Size, mtime and :func:`sample_sha256` of ``path``."""
    st = path.stat()
    return {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "sample_sha256": sample_sha256(path)}


def dataset_signature(samples: TrainingSamples) -> dict[str, Any]:
    """What the cached features of ``samples``' dataset depend on: ``meta/info.json``, the episode
    lengths and the :func:`file_signature` of every episodes metadata, data and video file."""
    ds = samples.dataset
    root = Path(ds.root)
    info = (root / "meta" / "info.json").read_bytes()
    return {
        "info_sha256": hashlib.sha256(info).hexdigest(),
        "episodes": {str(ep): ds.episode(ep).length for ep in ds.episode_indices},
        "files": {p.relative_to(root).as_posix(): file_signature(p) for p in ds.files()},
    }


def _diff(a: Any, b: Any, prefix: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += _diff(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    return [] if a == b else [f"{prefix.rstrip('.')}: cache {_short(b)} != now {_short(a)}"]


def _short(v: Any) -> str:
    s = json.dumps(v)
    return s if len(s) < 40 else s[:37] + "..."


# ---------------------------------------------------------------------------------------------- files
def _unit_path(dir: Path, camera_key: str, ep: int) -> Path:
    return dir / "vision" / camera_key / f"episode_{ep:06d}.npy"


def _text_path(dir: Path, prompt: str) -> Path:
    return dir / "text" / f"{hashlib.sha1(prompt.encode()).hexdigest()}.npy"


def used_prompts(samples: TrainingSamples) -> list[str]:
    """The distinct prompts (after overrides) of the samples' episodes, in first-use order."""
    out: dict[str, None] = {}
    for ep in samples.episodes:
        tasks = samples.dataset.episode_column("task_index", ep)
        for frame in np.unique(tasks, return_index=True)[1]:
            out[samples.prompt(ep, int(frame))] = None
    return list(out)


# ---------------------------------------------------------------------------------------------- plan
@dataclass(frozen=True)
class Unit:
    """One episode of one camera: ``length`` frames -> ``(length, P, Dv)`` float16."""

    episode: int
    camera_key: str
    length: int


@dataclass(frozen=True)
class CachePlan:
    dir: Path
    units: tuple[Unit, ...]
    todo: tuple[Unit, ...]
    prompts: tuple[str, ...]
    prompts_todo: tuple[str, ...]
    bytes_per_frame: int
    text_bytes: int

    @property
    def total_bytes(self) -> int:
        return sum(u.length for u in self.units) * self.bytes_per_frame + len(self.prompts) * self.text_bytes

    @property
    def todo_bytes(self) -> int:
        return (
            sum(u.length for u in self.todo) * self.bytes_per_frame + len(self.prompts_todo) * self.text_bytes
        )

    def describe(self) -> str:
        frames = sum(u.length for u in self.units)
        todo = sum(u.length for u in self.todo)
        free = shutil.disk_usage(_existing_parent(self.dir)).free
        return (
            f"feature cache {self.dir}\n"
            f"  {len(self.units)} units (episode x camera), {frames} frames, {len(self.prompts)} prompts; "
            f"{self.bytes_per_frame / 1024:.1f} KiB per frame (float16)\n"
            f"  size {_fmt_bytes(self.total_bytes)}; to compute: {len(self.todo)} units, {todo} frames, "
            f"{_fmt_bytes(self.todo_bytes)}; free disk {_fmt_bytes(free)}"
        )


def _existing_parent(path: Path) -> Path:
    while not path.exists():
        path = path.parent
    return path


def _fmt_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1024
    return f"{n:.1f} TiB"


def plan_cache(samples: TrainingSamples, fingerprint: dict[str, Any], root: str | os.PathLike) -> CachePlan:
    """What a cache of ``samples``' episodes and cameras holds, and which units are still missing."""
    dir = Path(root) / fingerprint_key(fingerprint)
    units = tuple(
        Unit(ep, key, samples.dataset.episode(ep).length)
        for ep in samples.episodes
        for _, key in samples.config.cameras
    )
    prompts = tuple(used_prompts(samples))
    p, dv = fingerprint["num_patches"], fingerprint["vision_dim"]
    itemsize = np.dtype(CACHE_DTYPE).itemsize
    return CachePlan(
        dir=dir,
        units=units,
        todo=tuple(u for u in units if not _unit_path(dir, u.camera_key, u.episode).exists()),
        prompts=prompts,
        prompts_todo=tuple(q for q in prompts if not _text_path(dir, q).exists()),
        bytes_per_frame=p * dv * itemsize,
        text_bytes=fingerprint["text_length"] * fingerprint["text_dim"] * itemsize,
    )


# ---------------------------------------------------------------------------------------------- build
def _frame_batches(samples: TrainingSamples, unit: Unit, batch: int) -> Iterator[torch.Tensor]:
    """uint8 (N, 3, H, W) batches of the unit's frames, resized as the training samples are."""
    size = samples.config.image_size
    frames: list[np.ndarray] = []
    for i, frame in enumerate(samples.dataset.iter_frames(unit.camera_key, unit.episode)):
        frames.append(frame)
        if len(frames) == batch or i == unit.length - 1:
            x = torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2).contiguous()  # (N, 3, H, W)
            yield resize_images(x, size) if size else x
            frames = []


def _build_unit(
    samples: TrainingSamples, encoders: Any, unit: Unit, path: Path, batch: int, bar: Any
) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    shape = (unit.length, encoders.num_patches, encoders.vision_dim)
    with atomic_file(path) as tmp:  # the unit exists only once it is complete
        out = np.lib.format.open_memmap(tmp, mode="w+", dtype=CACHE_DTYPE, shape=shape)
        start = 0
        for x in _frame_batches(samples, unit, batch):
            feats = encoders.encode_images(x)  # (N, P, Dv)
            out[start : start + len(x)] = feats.to("cpu", torch.float32).numpy()
            start += len(x)
            bar.update(len(x))
        if start != unit.length:
            raise RuntimeError(f"decoded {start} frames of episode {unit.episode}, expected {unit.length}")
        out.flush()
        del out


def _build_text(encoders: Any, dir: Path, prompts: Sequence[str], batch: int = 32) -> None:
    for i in range(0, len(prompts), batch):
        chunk = list(prompts[i : i + batch])
        feats = encoders.encode_text(chunk).to("cpu", torch.float32).numpy()  # (b, L, Dt)
        for prompt, f in zip(chunk, feats):
            path = _text_path(dir, prompt)
            path.parent.mkdir(parents=True, exist_ok=True)
            atomic_write(path, lambda file: np.save(file, f.astype(CACHE_DTYPE)))  # noqa: B023 (called now)


def build_cache(
    samples: TrainingSamples,
    encoders: Any,
    policy_config: Any,
    root: str | os.PathLike,
    batch_size: int = 64,
    progress: bool = True,
    log: Any = print,
    compute_dtype: str = "auto",
) -> FeatureCache:
    """Encode every frame of every camera of ``samples``' episodes once; resumes an interrupted build.

    ``encoders`` is a policy's :class:`~tvfdit.encoders.VisionLanguageEncoders`. Prints the size
    estimate before it starts. Returns the opened cache.
    """
    from tqdm.auto import tqdm

    fp = encoder_fingerprint(encoders, policy_config, compute_dtype)
    plan = plan_cache(samples, fp, root)
    log(plan.describe())
    dtype = resolve_compute_dtype(encoders, compute_dtype)
    if (plan.todo or plan.prompts_todo) and dtype != next(encoders.parameters()).dtype:
        encoders = copy.deepcopy(encoders).to(dtype)  # a cast copy: the caller's weights stay as they are
    plan.dir.mkdir(parents=True, exist_ok=True)
    sweep_leftovers(plan.dir, recursive=True)  # the temporary files of a killed build
    _check_or_write_meta(plan.dir, fp, dataset_signature(samples))
    _build_text(encoders, plan.dir, plan.prompts_todo)
    total = sum(u.length for u in plan.todo)
    with tqdm(total=total, unit="frame", desc="encoding frames", disable=not progress) as bar:
        for unit in plan.todo:
            bar.set_postfix_str(f"episode {unit.episode} {unit.camera_key}")
            _build_unit(
                samples, encoders, unit, _unit_path(plan.dir, unit.camera_key, unit.episode), batch_size, bar
            )
    write_json(plan.dir / "prompts.json", sorted(set(_read_prompts(plan.dir)) | set(plan.prompts)))
    return FeatureCache(plan.dir)


def _read_prompts(dir: Path) -> list[str]:
    path = dir / "prompts.json"
    return json.loads(path.read_text()) if path.exists() else []


def _check_or_write_meta(dir: Path, fp: dict[str, Any], signature: dict[str, Any]) -> None:
    for name, want in (("fingerprint.json", fp), ("dataset.json", signature)):
        path = dir / name
        if path.exists():
            have = json.loads(path.read_text())
            if name == "dataset.json" and want != have:
                raise _dataset_changed(dir, want, have)
            diff = _diff(want, have)
            if diff:
                raise CacheMismatchError(
                    f"{path} does not match ({'; '.join(diff[:4])}); delete {dir} and run tvfdit cache again"
                )
        else:
            write_json(path, want)


def _dataset_changed(dir: Path, now: dict[str, Any], then: dict[str, Any]) -> CacheMismatchError:
    """The error for a dataset that is not the one the cache in ``dir`` was built from: which files
    (and which of size, content, modification time) or which metadata changed, and how to rebuild."""
    resign = f"delete {dir / 'dataset.json'} and it is signed anew on next use"
    rebuild = f"Rebuild it: delete {dir} and run `tvfdit cache` again with the same options"
    if set(then) != set(now):  # a damaged or hand-edited signature: nothing to compare
        return CacheMismatchError(
            f"{dir / 'dataset.json'} is not a dataset signature (keys {sorted(then)}, not {sorted(now)}). "
            f"{rebuild}."
        )
    changed = _changed_files(now["files"], then["files"])
    changed += _diff(*({k: v for k, v in d.items() if k != "files"} for d in (now, then)))
    hint = ""
    if all(c.endswith("(modification time)") for c in changed):
        hint = (
            f" Only modification times changed (a copy that kept none?): if the files are the same, {resign}."
        )
    more = " ..." if len(changed) > 4 else ""
    return CacheMismatchError(
        f"the dataset changed since the feature cache {dir} was built, so its features would be stale: "
        f"{'; '.join(changed[:4])}{more}. {rebuild}.{hint}"
    )


def _changed_files(now: dict[str, dict], then: dict[str, dict]) -> list[str]:
    """``"<file> (<what changed>)"`` for each file whose :func:`file_signature` differs."""
    out = []
    for name in sorted(set(now) | set(then)):
        a, b = now.get(name), then.get(name)
        if a == b:
            continue
        if a is None or b is None:
            out.append(f"{name} ({'gone' if a is None else 'new'})")
            continue
        what = [f"size {b['size']} -> {a['size']} bytes"] if a["size"] != b["size"] else []
        what += ["content"] if a["sample_sha256"] != b["sample_sha256"] else []
        what += ["modification time"] if a["mtime_ns"] != b["mtime_ns"] else []
        out.append(f"{name} ({', '.join(what)})")
    return out


# ---------------------------------------------------------------------------------------------- read
class FeatureCache:
    """A built cache directory ``ROOT/<key>``: memory-mapped vision units and text features."""

    def __init__(self, dir: str | os.PathLike) -> None:
        self.dir = Path(dir)
        self.fingerprint = json.loads((self.dir / "fingerprint.json").read_text())
        self._vision: dict[tuple[str, int], np.ndarray] = {}
        self._text: dict[str, np.ndarray] = {}

    @classmethod
    def open(
        cls,
        root: str | os.PathLike,
        encoders: Any,
        policy_config: Any,
        samples: TrainingSamples,
        compute_dtype: str = "auto",
    ) -> FeatureCache:
        """The cache under ``root`` that matches these encoders and covers ``samples``.

        Raises :class:`CacheMismatchError` when ``root`` holds caches of other encoders only (naming
        what differs) or of another dataset, :class:`CacheIncompleteError` when units are missing.
        """
        root = Path(root)
        fp = encoder_fingerprint(encoders, policy_config, compute_dtype)
        dir = root / fingerprint_key(fp)
        if not (dir / "fingerprint.json").exists():
            raise _no_match_error(root, fp)
        _check_or_write_meta(dir, fp, dataset_signature(samples))
        plan = plan_cache(samples, fp, root)
        if plan.todo or plan.prompts_todo:
            missing = [f"episode {u.episode} {u.camera_key}" for u in plan.todo[:3]]
            missing += [f"prompt {q!r}" for q in plan.prompts_todo[:3]]
            raise CacheIncompleteError(
                f"the feature cache {dir} lacks {len(plan.todo)} units and {len(plan.prompts_todo)} prompts "
                f"(e.g. {', '.join(missing)}); run `tvfdit cache` with the same dataset, preset, weights, "
                "seed and prompt to complete it"
            )
        vision = (fp["num_patches"], fp["vision_dim"])
        for u in plan.units:
            _check_npy(_unit_path(dir, u.camera_key, u.episode), (u.length, *vision))
        for q in plan.prompts:
            _check_npy(_text_path(dir, q), (fp["text_length"], fp["text_dim"]))
        return cls(dir)

    def vision(self, camera_key: str, ep: int) -> np.ndarray:
        """Memory-mapped (frames, P, Dv) float16 tokens of one episode of one camera."""
        k = (camera_key, int(ep))
        if k not in self._vision:
            self._vision[k] = np.load(_unit_path(self.dir, camera_key, int(ep)), mmap_mode="r")
        return self._vision[k]

    def text(self, prompt: str) -> np.ndarray:
        """(L, Dt) float16 text tokens of ``prompt``."""
        if prompt not in self._text:
            path = _text_path(self.dir, prompt)
            if not path.exists():
                raise CacheIncompleteError(f"prompt {prompt!r} is not in the feature cache {self.dir}")
            self._text[prompt] = np.load(path)
        return self._text[prompt]

    def __getstate__(self) -> dict[str, Any]:  # DataLoader workers open their own memory maps
        return {**self.__dict__, "_vision": {}, "_text": {}}


def _check_npy(path: Path, shape: tuple[int, ...]) -> None:
    """:class:`CacheDamagedError` unless ``path`` is a C-order float16 ``.npy`` of ``shape`` whose size is
    its header's and its data's."""
    dtype = np.dtype(CACHE_DTYPE)
    data = math.prod(shape) * dtype.itemsize
    actual = path.stat().st_size
    header = _npy_header(path)
    fix = (
        "delete it and run `tvfdit cache` again with the same options (it recomputes only the missing units)"
    )
    if header is None:  # the size a header of this shape takes, as np.save writes it
        buf = io.BytesIO()
        d = {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False, "shape": shape}
        np.lib.format.write_array_header_1_0(buf, d)
        raise CacheDamagedError(
            f"the feature cache file {path} has no readable .npy header: {actual} bytes, expected "
            f"{len(buf.getvalue()) + data} ({dtype.name} {shape}); {fix}"
        )
    offset, got_shape, got_dtype = header
    if (got_shape, got_dtype) != (shape, dtype):
        raise CacheDamagedError(
            f"the feature cache file {path} holds {got_dtype} {got_shape}, not {dtype.name} {shape}; {fix}"
        )
    if actual != offset + data:
        raise CacheDamagedError(
            f"the feature cache file {path} is {'truncated' if actual < offset + data else 'over-long'}: "
            f"{actual} bytes, expected {offset + data} ({dtype.name} {shape} after a {offset}-byte header); {fix}"
        )


def _npy_header(path: Path) -> tuple[int, tuple[int, ...], np.dtype] | None:
    """(data offset, shape, dtype) of a C-order ``.npy`` file's header; None if it is not one."""
    fmt = np.lib.format
    try:
        with open(path, "rb") as f:
            version = fmt.read_magic(f)
            read = {(1, 0): fmt.read_array_header_1_0, (2, 0): fmt.read_array_header_2_0}[version]
            shape, fortran, dtype = read(f)
            return (f.tell(), tuple(shape), dtype) if not fortran else None
    except (ValueError, KeyError, EOFError, SyntaxError):
        return None


def _no_match_error(root: Path, fp: dict[str, Any]) -> Exception:
    others = sorted(p.parent for p in root.glob("*/fingerprint.json")) if root.exists() else []
    if not others:
        return CacheIncompleteError(
            f"no feature cache under {root}; build it with `tvfdit cache --dataset ... --out {root}` "
            "(same preset, weights and seed as training) or train without the cache"
        )
    lines = [
        f"{d.name}: " + "; ".join(_diff(fp, json.loads((d / "fingerprint.json").read_text()))[:3])
        for d in others
    ]
    return CacheMismatchError(
        f"the feature caches under {root} were built with other encoders and cannot be used "
        f"({' | '.join(lines)}). Rebuild with `tvfdit cache` using the training preset, --weights and "
        "--seed (random encoder weights come from the seed), or train without --cache"
    )


class CachedSamples(torch.utils.data.Dataset):
    """:class:`TrainingSamples` with cached features in place of images.

    An item: ``vision_features`` float16 (T, C, P, Dv), ``text_features`` float16 (L, Dt),
    ``actions`` (H, A), ``action_pad`` (H,), ``state`` (S,) if configured, episode/frame indices.
    """

    def __init__(self, samples: TrainingSamples, cache: FeatureCache) -> None:
        self.samples, self.cache = samples, cache
        self.index = samples.index

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, i: int) -> dict[str, Any]:
        ep, frame = (int(v) for v in self.index[i])
        idx = self.samples.frame_indices(frame)
        vision = np.stack(
            [self.cache.vision(key, ep)[idx] for _, key in self.samples.config.cameras], axis=1
        )  # (T, C, P, Dv)
        item = self.samples.sample(ep, frame, with_images=False)
        prompt = item.pop("prompt")
        item["vision_features"] = torch.from_numpy(vision)
        item["text_features"] = torch.from_numpy(self.cache.text(prompt))
        return item
