"""Training samples: frame windows and action chunks from a LeRobotDataset v3.

At step ``t`` of an episode of length ``L`` a sample holds, for every camera, the frames
``t-(T-1)s, ..., t-s, t`` (clamped at 0) and the actions ``t .. t+H-1`` (indices past ``L-1`` repeat
the last action and are marked in ``action_pad``). After default collation a batch is what
``TVFDiTPolicy.compute_loss`` takes::

    {"images": {camera: uint8 (B, T, 3, H, W)}, "prompt": list[str] (B),
     "actions": float32 (B, H, A) robot units, "action_pad": bool (B, H),
     "state": float32 (B, S) (only with state_key), "episode_index": (B,), "frame_index": (B,)}

:meth:`TrainingSamples.action_chunk` and :attr:`TrainingSamples.index` give the actions and the
(episode, frame) list without decoding any video (for the frozen-feature cache and its trainer).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from tvfdit.config import ConfigError
from tvfdit.data.errors import MissingFeatureError
from tvfdit.data.lerobot_v3 import LeRobotV3Dataset

# policy camera -> dataset key (ALOHA / CobotMagic naming)
ALOHA_CAMERAS: tuple[tuple[str, str], ...] = (
    ("top", "observation.images.cam_high"),
    ("left_wrist", "observation.images.cam_left_wrist"),
    ("right_wrist", "observation.images.cam_right_wrist"),
)


@dataclass(frozen=True)
class SampleConfig:
    """How samples are cut from a dataset.

    ``cameras``: (policy camera, dataset key) pairs. ``state_key``: include ``"state"`` from this
    column (None: no state). ``image_size``: resize to (H, W) (None: native size). ``prompt``: None
    uses each frame's task; a string replaces every task; a mapping (task -> prompt, or pairs)
    rewrites tasks and must cover every task of the selected episodes.
    """

    cameras: tuple[tuple[str, str], ...] = ALOHA_CAMERAS
    action_key: str = "action"
    state_key: str | None = None
    n_frames: int = 3
    frame_stride: int = 1
    chunk_size: int = 32
    image_size: tuple[int, int] | None = None
    prompt: str | tuple[tuple[str, str], ...] | None = None

    def __post_init__(self) -> None:
        if isinstance(self.cameras, Mapping):
            object.__setattr__(self, "cameras", tuple(self.cameras.items()))
        if isinstance(self.prompt, Mapping):
            object.__setattr__(self, "prompt", tuple(self.prompt.items()))
        if not self.cameras:
            raise ConfigError(
                "SampleConfig.cameras is empty; map at least one policy camera to a dataset key"
            )
        names = [c for c, _ in self.cameras]
        if len(set(names)) != len(names):
            raise ConfigError(f"SampleConfig.cameras has duplicate policy cameras: {names}")
        if self.n_frames < 1 or self.frame_stride < 1 or self.chunk_size < 1:
            raise ConfigError(
                f"SampleConfig: n_frames={self.n_frames}, frame_stride={self.frame_stride} and "
                f"chunk_size={self.chunk_size} must all be >= 1"
            )
        if self.image_size is not None and (len(self.image_size) != 2 or min(self.image_size) < 1):
            raise ConfigError(f"SampleConfig.image_size={self.image_size} must be (H, W) or None")

    @classmethod
    def from_policy(cls, policy_config: Any, **overrides: Any) -> SampleConfig:
        """Frames, stride, chunk, image size and state from a ``PolicyConfig``; ALOHA camera keys.

        The policy's cameras must be ``top``/``left_wrist``/``right_wrist`` unless ``cameras`` is given.
        """
        fields: dict[str, Any] = {
            "n_frames": policy_config.n_frames,
            "frame_stride": policy_config.frame_stride,
            "chunk_size": policy_config.chunk_size,
            "image_size": tuple(policy_config.image_size),
            "state_key": "observation.state" if policy_config.state_dim > 0 else None,
        }
        fields.update(overrides)
        if "cameras" not in overrides:
            default = dict(ALOHA_CAMERAS)
            unknown = [c for c in policy_config.cameras if c not in default]
            if unknown:
                raise ValueError(f"no default dataset key for policy cameras {unknown}; pass cameras=...")
            fields["cameras"] = tuple((c, default[c]) for c in policy_config.cameras)
        return cls(**fields)


def frame_window(t: int, n_frames: int, stride: int) -> np.ndarray:
    """Frame indices ``t-(T-1)s, ..., t-s, t`` clamped at 0 -> (T,) int64."""
    return np.maximum(t - stride * np.arange(n_frames - 1, -1, -1, dtype=np.int64), 0)


def action_chunk(actions: np.ndarray, t: int, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Actions ``t .. t+H-1`` of one episode ``actions`` (L, A) -> ``(chunk (H, A), pad (H,) bool)``.

    Steps past the end repeat the last action and have ``pad`` True.
    """
    steps = t + np.arange(horizon)
    pad = steps >= len(actions)
    return actions[np.minimum(steps, len(actions) - 1)], pad


def split_episodes(
    episodes: Sequence[int], val_fraction: float = 0.1, seed: int = 0
) -> tuple[list[int], list[int]]:
    """Held-out validation split by episode, deterministic in ``seed`` -> ``(train, val)`` (sorted).

    ``round(val_fraction * n)`` episodes (at least one when ``val_fraction > 0`` and n >= 2).
    """
    if not 0 <= val_fraction < 1:
        raise ValueError(f"val_fraction={val_fraction} must be in [0, 1)")
    eps = sorted(int(e) for e in episodes)
    n_val = round(val_fraction * len(eps))
    if val_fraction > 0 and len(eps) >= 2:
        n_val = min(max(n_val, 1), len(eps) - 1)
    perm = np.random.default_rng(seed).permutation(len(eps))
    val = sorted(eps[i] for i in perm[:n_val])
    held_out = set(val)
    return [e for e in eps if e not in held_out], val


def resize_images(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Bilinear (antialiased) resize of uint8 images ``(..., 3, H, W)`` -> ``(..., 3, h, w)`` uint8."""
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    lead = x.shape[:-3]
    y = F.interpolate(x.reshape(-1, *x.shape[-3:]).float(), size=size, mode="bilinear", antialias=True)
    return y.round_().clamp_(0, 255).to(torch.uint8).reshape(*lead, 3, *size)


class TrainingSamples(torch.utils.data.Dataset):
    """Every frame of the selected ``episodes`` of ``dataset`` as a training sample (see module doc).

    ``index`` is the (N, 2) int64 array of (episode, frame) pairs, in episode order.
    ``load_images=False`` leaves out ``"images"`` (a trainer on cached features adds them itself).
    """

    def __init__(
        self,
        dataset: LeRobotV3Dataset,
        config: SampleConfig | None = None,
        episodes: Sequence[int] | None = None,
        load_images: bool = True,
    ) -> None:
        self.dataset, self.config = dataset, config or SampleConfig()
        self.load_images = load_images
        cfg = self.config
        self.episodes = list(dataset.episode_indices if episodes is None else episodes)
        for ep in self.episodes:
            dataset.episode(ep)
        for cam, key in cfg.cameras:
            if key not in dataset.camera_keys:
                raise MissingFeatureError(
                    f"camera {cam!r} maps to {key!r}, which is not a camera of {dataset.root} "
                    f"(cameras: {dataset.camera_keys}); pass SampleConfig(cameras=...) with the right keys"
                )
        for field, key in (("action_key", cfg.action_key), ("state_key", cfg.state_key)):
            if key is not None and key not in dataset.features:
                raise MissingFeatureError(
                    f"SampleConfig.{field}={key!r} is not a feature of {dataset.root} "
                    f"(features: {sorted(dataset.features)}); set it to the right column"
                )
        self._prompts = self._resolve_prompts()
        lengths = [dataset.episode(ep).length for ep in self.episodes]
        self.index = np.stack(  # (N, 2): episode, frame
            [np.repeat(self.episodes, lengths), np.concatenate([np.arange(n) for n in lengths])], axis=1
        ).astype(np.int64)

    @property
    def prompts_used(self) -> list[str]:
        """The distinct prompts of the selected episodes' frames, sorted."""
        return sorted({self._prompts[i] for i in self._task_indices()})

    def _task_indices(self) -> set[int]:
        """The dataset task indices of the selected episodes' frames."""
        return {
            int(i) for ep in self.episodes for i in np.unique(self.dataset.episode_column("task_index", ep))
        }

    def _resolve_prompts(self) -> list[str]:
        """One prompt per dataset task index."""
        p = self.config.prompt
        if p is None:
            return list(self.dataset.tasks)
        if isinstance(p, str):
            return [p] * len(self.dataset.tasks)
        mapping = dict(p)
        used = {self.dataset.tasks[i] for i in self._task_indices()}
        missing = sorted(used - set(mapping))
        if missing:
            raise KeyError(
                f"the prompt mapping has no entry for tasks {missing} of {self.dataset.root}; "
                "add them or use a single prompt string"
            )
        return [mapping.get(t, t) for t in self.dataset.tasks]

    def __len__(self) -> int:
        return len(self.index)

    def prompt(self, ep: int, frame: int) -> str:
        """The prompt of frame ``frame`` of episode ``ep`` (after the override)."""
        return self._prompts[int(self.dataset.episode_column("task_index", ep)[frame])]

    def action_chunk(self, ep: int, frame: int) -> tuple[torch.Tensor, torch.Tensor]:
        """``(actions float32 (H, A), action_pad bool (H,))`` at ``frame`` of ``ep``; no video decoding."""
        acts = self.dataset.episode_column(self.config.action_key, ep)
        chunk, pad = action_chunk(acts, frame, self.config.chunk_size)
        return torch.from_numpy(np.array(chunk, dtype=np.float32)), torch.from_numpy(pad)

    def frame_indices(self, frame: int) -> np.ndarray:
        """The (T,) frame indices of the window ending at ``frame``."""
        return frame_window(frame, self.config.n_frames, self.config.frame_stride)

    def images(self, ep: int, frame: int) -> dict[str, torch.Tensor]:
        """``{camera: uint8 (T, 3, H, W)}`` for the window ending at ``frame`` of ``ep``."""
        idx = self.frame_indices(frame)
        out = {}
        for cam, key in self.config.cameras:
            x = torch.from_numpy(self.dataset.frames(key, ep, idx)).permute(0, 3, 1, 2).contiguous()
            out[cam] = resize_images(x, self.config.image_size) if self.config.image_size else x
        return out

    def sample(self, ep: int, frame: int, with_images: bool = True) -> dict[str, Any]:
        """The sample at ``frame`` of episode ``ep`` (``with_images=False`` skips the video)."""
        actions, pad = self.action_chunk(ep, frame)
        out: dict[str, Any] = {}
        if with_images:
            out["images"] = self.images(ep, frame)
        out.update(prompt=self.prompt(ep, frame), actions=actions, action_pad=pad)
        if self.config.state_key is not None:
            state = self.dataset.episode_column(self.config.state_key, ep)[frame]
            out["state"] = torch.from_numpy(np.array(state, dtype=np.float32).reshape(-1))
        out.update(episode_index=int(ep), frame_index=int(frame))
        return out

    def __getitem__(self, i: int) -> dict[str, Any]:
        ep, frame = self.index[i]
        return self.sample(int(ep), int(frame), with_images=self.load_images)
