"""Adapter attention maps drawn on the cameras (``tvfdit explain``): heat maps over the patch grid.

A map is one prompt token's (or the prompt's mean) attention to the current frame's patches, from
:class:`~tvfdit.models.attention_maps.AttentionMaps`; each patch is one cell of the encoders' grid,
shown as a block over the pixels it covers. The cameras of a row share one colour scale (the row's
largest patch weight is full colour), so the panels compare across cameras; each panel's title gives
the share of the token's whole attention (over all frames and cameras) that lands on that camera's
current frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

CMAP = "inferno"
ALPHA = 0.7  # the heat map's weight over the image at the row's largest patch weight


def upsample(grid_map: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(g, g) patch weights -> (H, W), each patch a block over the pixels it covers (nearest)."""
    g = grid_map.shape[0]
    rows = np.arange(size[0]) * g // size[0]
    cols = np.arange(size[1]) * g // size[1]
    return grid_map[rows][:, cols]


def overlay(image: np.ndarray, grid_map: np.ndarray, vmax: float) -> np.ndarray:
    """uint8 (H, W, 3) ``image`` blended with (g, g) ``grid_map`` in :data:`CMAP`, scaled to ``vmax``."""
    from matplotlib import colormaps

    heat = np.clip(upsample(grid_map, image.shape[:2]) / max(vmax, 1e-12), 0.0, 1.0)  # (H, W)
    colour = colormaps[CMAP](heat)[..., :3] * 255.0  # (H, W, 3)
    alpha = ALPHA * heat[..., None]  # the image shows through where the attention is low
    return ((1 - alpha) * image.astype(np.float64) + alpha * colour).round().astype(np.uint8)


def overlay_row(images: Sequence[np.ndarray], maps: np.ndarray) -> np.ndarray:
    """The cameras' images (C of (H, W, 3)) side by side, each with its (g, g) map of ``maps`` (C, g, g)
    on the row's shared scale -> uint8 (H, C*W, 3) (a video frame)."""
    vmax = float(maps.max())
    return np.concatenate([overlay(img, m, vmax) for img, m in zip(images, maps, strict=True)], axis=1)


def plot_attention_row(
    images: Sequence[np.ndarray],
    maps: np.ndarray,
    cameras: Sequence[str],
    shares: Sequence[float],
    path: str | Path,
    title: str,
) -> Path:
    """One PNG: a panel per camera with its map of ``maps`` (C, g, g) over the image, a shared colour bar."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    vmax = float(maps.max())
    fig, axes = plt.subplots(1, len(cameras), figsize=(3.0 * len(cameras), 3.3), squeeze=False)
    for ax, img, m, cam, share in zip(axes[0], images, maps, cameras, shares, strict=True):
        ax.imshow(overlay(img, m, vmax))
        ax.set_title(f"{cam}: {share:.0%} of the attention", fontsize=8)
        ax.axis("off")
    mappable = plt.cm.ScalarMappable(cmap=CMAP, norm=matplotlib.colors.Normalize(0.0, vmax))
    bar = fig.colorbar(mappable, ax=axes[0].tolist(), fraction=0.02, pad=0.01)
    bar.ax.tick_params(labelsize=6)
    bar.set_label("attention weight per patch", fontsize=7)
    fig.suptitle(title, fontsize=9)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path
