"""Checks of the observation and batch dictionaries; every error names the key and the fix.

Observation (what ``sample_actions`` takes)::

    {"images": {camera: uint8 (B, T, 3, H, W)},   # every camera of config.cameras, T = config.n_frames
     "prompt": str | list[str] (B),
     "state":  float32 (B, S)}                     # only when config.state_dim > 0

Training batch (what ``compute_loss`` takes): the observation plus
``"actions"`` float32 (B, H, A) in robot units and optionally ``"action_pad"`` bool (B, H), True where
a step lies past the episode end. Instead of ``images`` / ``prompt`` a batch may carry frozen features
from the feature cache: ``"vision_features"`` (B, T, C, P, Dv) and ``"text_features"`` (B, L, Dt).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch

from tvfdit.config import PolicyConfig
from tvfdit.errors import ObservationError


def batch_size_of(obs: Mapping[str, Any], cfg: PolicyConfig) -> int:
    if "vision_features" in obs:
        return int(obs["vision_features"].shape[0])
    if "images" in obs and isinstance(obs["images"], Mapping) and obs["images"]:
        return int(next(iter(obs["images"].values())).shape[0])
    raise ObservationError(
        "observation has no 'images' (dict camera -> uint8 (B, T, 3, H, W)) and no 'vision_features'"
    )


def check_images(images: Any, cfg: PolicyConfig) -> int:
    """Validate ``images``; returns B."""
    if not isinstance(images, Mapping):
        raise ObservationError(
            f"observation['images'] must be a dict camera -> tensor, got {type(images).__name__}"
        )
    missing = [c for c in cfg.cameras if c not in images]
    if missing:
        raise ObservationError(
            f"missing camera(s) {missing} in observation['images'] (have {sorted(images)}); the policy was "
            f"configured for cameras {list(cfg.cameras)}: map your camera names to these"
        )
    batch = None
    h, w = cfg.image_size
    for cam in cfg.cameras:
        x = images[cam]
        if not isinstance(x, torch.Tensor):
            raise ObservationError(f"camera {cam!r}: expected a torch.Tensor, got {type(x).__name__}")
        if x.dtype != torch.uint8:
            raise ObservationError(f"camera {cam!r}: expected uint8 pixels 0..255, got {x.dtype}")
        if x.ndim != 5:
            raise ObservationError(
                f"camera {cam!r}: expected shape (B, T={cfg.n_frames}, 3, {h}, {w}), got {tuple(x.shape)}"
            )
        if x.shape[2] != 3:
            hint = " (channels-last? permute to (B, T, 3, H, W))" if x.shape[-1] == 3 else ""
            raise ObservationError(
                f"camera {cam!r}: expected 3 channels at dim 2, got shape {tuple(x.shape)}{hint}"
            )
        if x.shape[1] != cfg.n_frames:
            raise ObservationError(
                f"camera {cam!r}: got {x.shape[1]} frames, the policy needs n_frames={cfg.n_frames} "
                f"(frames t-{cfg.n_frames - 1}s .. t with stride s={cfg.frame_stride})"
            )
        if tuple(x.shape[-2:]) != (h, w):
            raise ObservationError(
                f"camera {cam!r}: image size {tuple(x.shape[-2:])} but the policy was configured for "
                f"image_size={(h, w)}; resize the camera images to {h}x{w} before calling the policy"
            )
        if batch is None:
            batch = x.shape[0]
        elif x.shape[0] != batch:
            raise ObservationError(
                f"camera {cam!r}: batch size {x.shape[0]} differs from the others ({batch})"
            )
    return int(batch)


def check_prompts(prompt: Any, batch: int) -> list[str]:
    if isinstance(prompt, str):
        return [prompt] * batch
    if not isinstance(prompt, (list, tuple)) or not all(isinstance(p, str) for p in prompt):
        raise ObservationError("observation['prompt'] must be a string or a list of strings (one per sample)")
    if len(prompt) != batch:
        raise ObservationError(f"observation['prompt'] has {len(prompt)} prompts for a batch of {batch}")
    return list(prompt)


def check_finite(name: str, x: torch.Tensor) -> None:
    if not torch.is_floating_point(x):
        raise ObservationError(f"{name} must be a floating-point tensor, got {x.dtype}")
    # One reduction instead of an elementwise test: a sum is finite iff every term is, unless finite
    # terms overflow it. fp16/bf16 terms summed in fp32 cannot (|sum| <= 3.4e38 for any size that fits
    # in memory); an fp32 sum can, so a non-finite sum is confirmed elementwise before it is an error.
    # (The elementwise test took a tenth of a cached training step of the ``tiny`` preset.)
    low_precision = x.dtype in (torch.float16, torch.bfloat16)
    if torch.isfinite(x.sum(dtype=torch.float32 if low_precision else x.dtype)):
        return
    finite = torch.isfinite(x)
    if not finite.all():
        bad = torch.nonzero(~finite)[0].tolist()
        raise ObservationError(f"{name} contains NaN or inf (first at index {bad}); check the data source")


def check_state(obs: Mapping[str, Any], cfg: PolicyConfig, batch: int) -> torch.Tensor | None:
    if cfg.state_dim == 0:
        return None
    if "state" not in obs:
        raise ObservationError(
            f"the policy uses a state token (state_dim={cfg.state_dim}); observation['state'] is missing"
        )
    s = obs["state"]
    if not isinstance(s, torch.Tensor) or tuple(s.shape) != (batch, cfg.state_dim):
        shape = tuple(s.shape) if isinstance(s, torch.Tensor) else type(s).__name__
        raise ObservationError(f"observation['state'] must be (B={batch}, {cfg.state_dim}), got {shape}")
    check_finite("observation['state']", s)
    return s


def check_features(obs: Mapping[str, Any], cfg: PolicyConfig, vision_dim: int, text_dim: int) -> int:
    v = obs["vision_features"]
    if (
        v.ndim != 5
        or v.shape[1] != cfg.n_frames
        or v.shape[2] != len(cfg.cameras)
        or v.shape[-1] != vision_dim
    ):
        raise ObservationError(
            f"vision_features must be (B, T={cfg.n_frames}, C={len(cfg.cameras)}, P, Dv={vision_dim}), got "
            f"{tuple(v.shape)}; was the feature cache built for another encoder or camera set?"
        )
    if "text_features" in obs:
        t = obs["text_features"]
        if t.ndim != 3 or t.shape[0] != v.shape[0] or t.shape[-1] != text_dim:
            raise ObservationError(f"text_features must be (B, L, Dt={text_dim}), got {tuple(t.shape)}")
    check_finite("vision_features", v)
    return int(v.shape[0])


def check_actions(
    batch: Mapping[str, Any], cfg: PolicyConfig, b: int
) -> tuple[torch.Tensor, torch.Tensor | None]:
    if "actions" not in batch:
        raise ObservationError("training batch has no 'actions' (B, H, A) float tensor")
    a = batch["actions"]
    want = (b, cfg.chunk_size, cfg.action_dim)
    if not isinstance(a, torch.Tensor) or tuple(a.shape) != want:
        got = tuple(a.shape) if isinstance(a, torch.Tensor) else type(a).__name__
        raise ObservationError(f"batch['actions'] must be (B, H, A) = {want}, got {got}")
    check_finite("batch['actions']", a)
    pad = batch.get("action_pad")
    if pad is not None and (pad.dtype != torch.bool or tuple(pad.shape) != want[:2]):
        raise ObservationError(
            f"batch['action_pad'] must be bool {want[:2]}, got {pad.dtype} {tuple(pad.shape)}"
        )
    return a, pad
