"""Helpers shared by the tests (importable as ``helpers``)."""

from __future__ import annotations

import numpy as np
import torch

from tvfdit.config import PolicyConfig


def make_observation(
    cfg: PolicyConfig, batch: int = 2, seed: int = 0, prompt: str = "pick up the cube"
) -> dict:
    g = torch.Generator().manual_seed(seed)
    h, w = cfg.image_size
    images = {
        cam: torch.randint(0, 256, (batch, cfg.n_frames, 3, h, w), generator=g, dtype=torch.uint8)
        for cam in cfg.cameras
    }
    obs = {"images": images, "prompt": [f"{prompt} {i}" for i in range(batch)]}
    if cfg.state_dim:
        obs["state"] = torch.randn(batch, cfg.state_dim, generator=g)
    return obs


def unit_stats(action_dim: int) -> dict[str, np.ndarray]:
    return {"min": -np.ones(action_dim), "max": np.ones(action_dim)}


def shallow(cfg, encoders: bool = True):
    """``tiny`` with one block in the adapter and two in the expert (one cross-attends) and, with
    ``encoders``, one per vision/text tower: every kind of module ``tiny`` has, about a third of the
    graph for ``torch.compile`` to compile."""
    from dataclasses import replace

    enc = cfg.encoder
    if encoders:
        depth1 = tuple((k, 1 if k == "depth" else v) for k, v in enc.dinov3.model_kwargs)
        enc = replace(enc, dinov3=replace(enc.dinov3, model_kwargs=depth1),
                      siglip2=replace(enc.siglip2, vision_layers=1, text_layers=1))  # fmt: skip
    return cfg.replace(
        encoder=enc, adapter=replace(cfg.adapter, layers=1), expert=replace(cfg.expert, layers=2)
    )
