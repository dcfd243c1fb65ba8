"""Conditioners: an observation's images and prompt -> the condition tokens (B, N, D) the action expert
cross-attends to. One per encoder family, one interface, used by training and the inference engine::

    encoded = conditioner.encode(obs, encoders, prompts, history)  # the frozen encoders' share
    tokens = conditioner(encoded)                                  # the trainable share, (B, N, D)

- :class:`AdapterConditioner` (DINOv3 + SigLIP2, DINOv3 + SmolLM2): per-image patch tokens and the
  prompt's text tokens through the :class:`~tvfdit.models.adapter.Adapter`, plus the optional
  :class:`~tvfdit.models.readout.Readout` tokens. With a :class:`FrameHistory` (the engine's, for one
  observation's stream of frames) a frame is encoded and projected to the adapter's keys/values once,
  while it stays in the T-frame history.
- :class:`SmolVLMConditioner` (baseline i): images and prompt through SmolVLM2 jointly, its hidden
  states projected to the expert's width. Nothing to reuse between frames: it ignores a history.

The frozen encoders and the prompt features belong to the policy and are passed in: a conditioner holds
only trainable parameters.
"""

from __future__ import annotations

from collections.abc import Hashable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from tvfdit.config import PolicyConfig
from tvfdit.layers import GatedRMSNorm
from tvfdit.models import inputs
from tvfdit.models.adapter import KV, Adapter
from tvfdit.models.prompts import PromptFeatures
from tvfdit.models.readout import Readout

FrameIds = Sequence[Hashable] | Mapping[str, Sequence[Hashable]]
FrameKey = tuple[str, Hashable]  # (camera, frame id)


@dataclass
class Encoded:
    """What the frozen encoders made of an observation, for :meth:`Conditioner.forward`."""

    text: torch.Tensor | None  # (B, L, Dt) prompt features (adapter family)
    vision: torch.Tensor | None = None  # (B, T, C, P, Dv) all frames (plain path), or
    new_vision: torch.Tensor | None = None  # (F, P, Dv) only the frames new to the history
    new_keys: list[FrameKey] | None = None  # ... their keys
    keys: list[FrameKey] | None = None  # all the observation's frame keys, token order
    history: FrameHistory | None = None
    joint: torch.Tensor | None = None  # (B, N, Dj) SmolVLM2 hidden states
    images: int = 0  # images that went through the encoders


class FrameHistory:
    """Per (camera, frame id), the adapter keys/values of a frame (:meth:`Adapter.frame_kv`) and its
    read-out tokens, kept while the frame stays in the T-frame history of a stream of observations."""

    def __init__(self) -> None:
        self.frames: dict[FrameKey, tuple[list[KV], torch.Tensor | None]] = {}

    def reset(self) -> None:
        self.frames.clear()

    def split(
        self, images: Mapping[str, torch.Tensor], frame_ids: FrameIds, cfg: PolicyConfig
    ) -> tuple[list[tuple[FrameKey, torch.Tensor]], list[FrameKey]]:
        """``(new, keys)``: the images (3, H, W) of the frames not seen before, with their keys, and all
        the observation's frame keys in token order (frame-major: slot, then camera)."""
        b = inputs.check_images(images, cfg)
        ids = frame_ids if isinstance(frame_ids, Mapping) else {cam: frame_ids for cam in cfg.cameras}
        if b != 1 or any(len(ids.get(cam, ())) != cfg.n_frames for cam in cfg.cameras):
            raise inputs.ObservationError(
                f"frame_ids must name the {cfg.n_frames} frames of each camera of a single observation "
                f"(batch 1), got {frame_ids!r} for a batch of {b}"
            )
        keys = [(cam, ids[cam][t]) for t in range(cfg.n_frames) for cam in cfg.cameras]
        n_cams = len(cfg.cameras)
        new = [(k, images[k[0]][0, i // n_cams]) for i, k in enumerate(keys) if k not in self.frames]
        return new, keys


class Conditioner(nn.Module):
    """The interface: :meth:`encode` (frozen) then ``forward`` (trainable) -> (B, N, D)."""

    def encode(
        self,
        obs: Mapping[str, Any],
        encoders: Any,
        prompts: PromptFeatures,
        history: FrameHistory | None = None,
        frame_ids: FrameIds | None = None,
    ) -> Encoded:
        raise NotImplementedError

    def forward(self, encoded: Encoded) -> torch.Tensor:
        raise NotImplementedError

    def parts(self) -> dict[str, nn.Module]:
        """The trainable modules by name (parameter counts, casting, column-major weights)."""
        raise NotImplementedError

    def compiled_parts(self) -> list[nn.Module]:
        """The modules the inference engine compiles (their ``forward`` is what runs per chunk)."""
        raise NotImplementedError


class AdapterConditioner(Conditioner):
    def __init__(self, cfg: PolicyConfig, encoders: Any) -> None:
        super().__init__()
        self.config = cfg
        n_cams = len(cfg.cameras)
        self.adapter = Adapter(
            cfg.adapter, encoders.vision_dim, encoders.text_dim, n_cams, cfg.n_frames, encoders.num_patches
        )
        self.readout = (
            Readout(cfg.readout, cfg.adapter.width, n_cams, encoders.num_patches)
            if cfg.readout is not None
            else None
        )

    def parts(self) -> dict[str, nn.Module]:
        return {"adapter": self.adapter, **({"readout": self.readout} if self.readout is not None else {})}

    def compiled_parts(self) -> list[nn.Module]:
        return [self.adapter]

    def encode(self, obs, encoders, prompts, history=None, frame_ids=None) -> Encoded:
        cfg = self.config
        device = self.adapter.camera_emb.device
        if "vision_features" in obs:  # a training batch from the feature cache
            b = inputs.check_features(obs, cfg, encoders.vision_dim, encoders.text_dim)
            out = Encoded(None, vision=obs["vision_features"].to(device))
        elif history is not None and frame_ids is not None:
            new, keys = history.split(obs.get("images"), frame_ids, cfg)
            feats = encoders.encode_images(torch.stack([img for _, img in new])) if new else None
            b = 1
            out = Encoded(None, new_vision=feats, new_keys=[k for k, _ in new], keys=keys, history=history)
            out.images = len(new)
        else:
            b = inputs.check_images(obs.get("images"), cfg)
            out = Encoded(None, vision=encode_images(obs["images"], encoders, cfg))
            out.images = b * cfg.n_frames * len(cfg.cameras)
        if "text_features" in obs:
            out.text = obs["text_features"].to(device)
        else:
            out.text = prompts(inputs.check_prompts(obs.get("prompt"), b), device)
        return out

    def forward(self, encoded: Encoded) -> torch.Tensor:
        """(B, L, D) adapter tokens, then the read-out tokens (B, C*K, D) if configured."""
        adapter, text = self.adapter, encoded.text
        if encoded.history is None:
            projected = adapter.project(encoded.vision)  # (B, T, C, P, D)
            cond = adapter(text, adapter.image_kv(projected))
            readout = self.readout.current(projected) if self.readout is not None else None
        else:
            kv, readout = self._history_kv(encoded)
            cond = adapter(text, kv)
        return cond if readout is None else torch.cat([cond, readout.to(cond.dtype)], dim=1)

    def _history_kv(self, encoded: Encoded) -> tuple[list[KV], torch.Tensor | None]:
        """The observation's per-block keys/values and current read-out tokens (1, C*K, D) from the
        history, after projecting the new frames into it."""
        cfg, history, keys = self.config, encoded.history, encoded.keys
        if encoded.new_keys:
            cams = [cfg.cameras.index(key[0]) for key in encoded.new_keys]
            projected = self.adapter.project(encoded.new_vision)  # (F, P, D)
            readout = self.readout(projected, cams) if self.readout is not None else None
            parts = self.adapter.frame_kv(projected, cams)  # per block two (F, P, D)
            for i, key in enumerate(encoded.new_keys):
                history.frames[key] = (
                    [(k[i], v[i]) for k, v in parts],
                    None if readout is None else readout[i],
                )
        history.frames = {k: history.frames[k] for k in keys}  # forget frames that left the history
        n_cams = len(cfg.cameras)
        slots = [i // n_cams for i in range(len(keys))]
        kv = self.adapter.history_kv([history.frames[k][0] for k in keys], slots)
        readout = None
        if self.readout is not None:  # the current frames' (the last slot's), camera order
            readout = torch.cat([history.frames[k][1] for k in keys[-n_cams:]])[None]
        return kv, readout


class SmolVLMConditioner(Conditioner):
    def __init__(self, cfg: PolicyConfig, encoders: Any) -> None:
        super().__init__()
        self.config = cfg
        d = cfg.cond_width
        self.proj = nn.Sequential(nn.Linear(encoders.smolvlm2.out_dim, d), GatedRMSNorm(d))

    def parts(self) -> dict[str, nn.Module]:
        return {"cond_proj": self.proj}

    def compiled_parts(self) -> list[nn.Module]:
        return []

    def encode(self, obs, encoders, prompts, history=None, frame_ids=None) -> Encoded:
        cfg = self.config
        b = inputs.check_images(obs.get("images"), cfg)
        text = inputs.check_prompts(obs.get("prompt"), b)
        stacked = torch.stack([obs["images"][cam] for cam in cfg.cameras], dim=2)  # (B, T, C, 3, H, W)
        hidden = encoders.encode_joint(stacked.flatten(1, 2), text)  # (B, N, Dj)
        return Encoded(None, joint=hidden, images=b * cfg.n_frames * len(cfg.cameras))

    def forward(self, encoded: Encoded) -> torch.Tensor:
        return self.proj(encoded.joint.to(self.proj[0].weight.dtype))


def build_conditioner(cfg: PolicyConfig, encoders: Any) -> Conditioner:
    return (
        AdapterConditioner(cfg, encoders)
        if cfg.encoder.per_frame_features
        else SmolVLMConditioner(cfg, encoders)
    )


def encode_images(images: Mapping[str, torch.Tensor], encoders: Any, cfg: PolicyConfig) -> torch.Tensor:
    """{camera: uint8 (B, T, 3, H, W)} -> frozen features (B, T, C, P, Dv)."""
    b = inputs.check_images(images, cfg)
    t, c = cfg.n_frames, len(cfg.cameras)
    stacked = torch.stack([images[cam] for cam in cfg.cameras], dim=2)  # (B, T, C, 3, H, W)
    feats = encoders.encode_images(stacked.flatten(0, 2))  # (B*T*C, P, Dv)
    return feats.view(b, t, c, *feats.shape[1:])
