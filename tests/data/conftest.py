"""Fixtures for the data tests: tiny synthetic LeRobotDataset v3 datasets."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tvfdit.data.lerobot_v3_write import LeRobotV3Writer, vector_feature, video_feature
from tvfdit.data.video import VideoEncoding
from tvfdit.data.windows import ALOHA_CAMERAS

CAMS = tuple(key for _, key in ALOHA_CAMERAS)


def smooth_frames(ep: int, length: int, cam: int, size: tuple[int, int]) -> np.ndarray:
    """(L, H, W, 3) uint8: a gradient whose colour encodes (episode, frame, camera)."""
    h, w = size
    t = np.arange(length)[:, None, None]
    x = np.arange(w)[None, None, :] * 2
    img = np.empty((length, h, w, 3), np.uint8)
    img[..., 0] = (30 + 40 * ep) % 256
    img[..., 1] = np.broadcast_to((4 * t + x) % 256, (length, h, w))
    img[..., 2] = 60 + 80 * cam
    return img


def episode_arrays(ep: int, length: int, size: tuple[int, int], noise: bool) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(ep)
    data: dict[str, np.ndarray] = {}
    for c, key in enumerate(CAMS):
        if noise:
            data[key] = rng.integers(0, 256, (length, *size, 3), dtype=np.uint8)
        else:
            data[key] = smooth_frames(ep, length, c, size)
    action = (0.1 * np.arange(14)[None] + ep + 0.01 * np.arange(length)[:, None]).astype(np.float32)
    data["observation.state"] = action - 0.5
    data["action"] = action
    return data


@pytest.fixture
def make_v3(tmp_path: Path):
    """Factory: ``make_v3(lengths, tasks=..., lossless=..., noise=...) -> (root, [episode arrays])``."""

    def make(
        lengths: tuple[int, ...] = (12, 20, 7),
        tasks: tuple[str, ...] | None = None,
        size: tuple[int, int] = (32, 48),
        lossless: bool = True,
        noise: bool = True,
        name: str = "ds",
        **writer_kw,
    ) -> tuple[Path, list[dict[str, np.ndarray]]]:
        tasks = tasks or tuple(f"task {i % 2}" for i in range(len(lengths)))
        feats = {k: video_feature(*size) for k in CAMS}
        feats["observation.state"] = vector_feature(14)
        feats["action"] = vector_feature(14)
        root = tmp_path / name
        episodes = []
        enc = VideoEncoding(lossless=lossless)
        with LeRobotV3Writer(root, 50, feats, robot_type="aloha", encoding=enc, **writer_kw) as w:
            for ep, (length, task) in enumerate(zip(lengths, tasks)):
                data = episode_arrays(ep, length, size, noise)
                w.add_episode(data, task=task)
                episodes.append(data)
        return root, episodes

    return make
