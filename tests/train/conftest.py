"""Fixtures for the training tests: one tiny dataset (4 episodes x 12 frames, 3 cameras)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tvfdit.data.lerobot_v3_write import LeRobotV3Writer, vector_feature, video_feature
from tvfdit.data.video import VideoEncoding
from tvfdit.data.windows import ALOHA_CAMERAS
from tvfdit.train.config import get_train_preset

LENGTHS = (12, 12, 12, 12)
SIZE = (32, 48)


def write_dataset(
    root: Path,
    lengths=LENGTHS,
    seed: int = 0,
    task: str = "transfer the cube",
    action_dim: int = 14,
    fps: int = 50,
) -> Path:
    """Smooth frames; actions: sinusoids whose phase depends on the episode (learnable from t)."""
    rng = np.random.default_rng(seed)
    feats = {key: video_feature(*SIZE) for _, key in ALOHA_CAMERAS}
    feats["action"] = vector_feature(action_dim)
    feats["observation.state"] = vector_feature(14)
    with LeRobotV3Writer(root, fps, feats, robot_type="aloha", encoding=VideoEncoding(lossless=True)) as w:
        for ep, n in enumerate(lengths):
            t = np.arange(n)[:, None]
            data = {}
            for c, (_, key) in enumerate(ALOHA_CAMERAS):
                img = np.zeros((n, *SIZE, 3), np.uint8)
                img[..., 0] = (40 * ep + 10 * c) % 256
                img[..., 1] = (8 * t[:, :, None] + np.arange(SIZE[1])[None, None]) % 256
                img[..., 2] = rng.integers(0, 50)
                data[key] = img
            wave = np.sin(0.3 * t + 0.5 * ep + np.arange(max(action_dim, 14))[None]).astype(np.float32)
            data["action"] = wave[:, :action_dim]
            data["observation.state"] = (3.0 * wave[:, :14] + 1.0).astype(np.float32)
            w.add_episode(data, task=task)
    return root


@pytest.fixture(scope="session")
def make_dataset():
    """:func:`write_dataset`, for tests that write datasets of their own."""
    return write_dataset


@pytest.fixture(scope="session")
def dataset_root(tmp_path_factory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("train-data") / "ds")


@pytest.fixture(scope="session")
def other_dataset_root(tmp_path_factory) -> Path:
    """The same episodes and lengths as ``dataset_root``, other pixels."""
    return write_dataset(tmp_path_factory.mktemp("train-data-other") / "ds", seed=1)


@pytest.fixture
def small_recipe():
    """tiny recipe at test size: 4-sample micro-batches, 2 of them per optimizer update."""
    return get_train_preset("tiny").replace(
        steps=8, batch_size=4, grad_accum=2, val_fraction=0.25, val_every=4, val_samples=8,
        log_every=1, checkpoint_every=4, keep_checkpoints=2, warmup=2,
    )  # fmt: skip
