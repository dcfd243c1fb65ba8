"""Reading a dataset written by lerobot 0.6.1 itself (see tests/fixtures/README.md)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tvfdit.data.lerobot_v3 import LeRobotV3Dataset
from tvfdit.data.stats import policy_stats
from tvfdit.data.windows import ALOHA_CAMERAS

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "lerobot_v3_aloha_small"
CAMS = tuple(key for _, key in ALOHA_CAMERAS)
LENGTHS = [30, 45, 20, 60, 35]
TASKS = {
    0: "transfer the cube.",
    1: "pick up the cube with the right arm and hand it to the left arm.",
    2: "transfer the cube.",
    3: "insert the peg into the socket.",
    4: "pick up the cube with the right arm and hand it to the left arm.",
}
AV1_TOL = 4  # levels: AV1 is lossy, lerobot's own reader gives e.g. (28, 0, 138) for (30, 0, 140)

pytestmark = pytest.mark.skipif(not FIXTURE.exists(), reason="lerobot fixture not available")


def expected_rgb(ep: int, t: int, cam: int) -> np.ndarray:
    return np.array([30 + 40 * ep, 4 * t, 60 + 80 * cam])


@pytest.fixture(scope="module")
def ds() -> LeRobotV3Dataset:
    return LeRobotV3Dataset(FIXTURE)


def test_metadata(ds):
    assert ds.fps == 50 and ds.num_episodes == 5 and ds.num_frames == 190
    assert [ds.episode(e).length for e in ds.episode_indices] == LENGTHS
    assert ds.camera_keys == list(CAMS)
    assert sorted(ds.tasks) == sorted(set(TASKS.values())) and len(ds.tasks) == 3
    for ep, task in TASKS.items():
        assert ds.episode(ep).tasks == (task,)
        assert ds.frame_task(ep, LENGTHS[ep] - 1) == task


def test_actions_and_state_exact(ds):
    for ep, n in enumerate(LENGTHS):
        want = (0.1 * np.arange(14)[None] + ep + 0.01 * np.arange(n)[:, None]).astype(np.float32)
        np.testing.assert_allclose(ds.episode_column("action", ep), want, atol=1e-6)
        np.testing.assert_allclose(ds.episode_column("observation.state", ep), want - 0.5, atol=1e-6)
        np.testing.assert_array_equal(ds.episode_column("frame_index", ep), np.arange(n))


@pytest.mark.parametrize("cam", [0, 1, 2])
def test_frames_follow_formula_in_every_episode_of_the_shared_file(ds, cam):
    # all five episodes live in one mp4 per camera: reading episode e must not return its neighbour
    for ep, n in enumerate(LENGTHS):
        frames = [0, 1, n // 2, n - 1]
        got = ds.frames(CAMS[cam], ep, frames).reshape(len(frames), -1, 3).mean(1)
        want = np.stack([expected_rgb(ep, t, cam) for t in frames])
        np.testing.assert_allclose(got, want, atol=AV1_TOL, err_msg=f"episode {ep}, camera {cam}")


def test_iterating_an_episode_and_seeking_back(ds):
    frames = np.stack(list(ds.iter_frames(CAMS[0], 3)))
    assert frames.shape == (60, 64, 80, 3)
    np.testing.assert_allclose(frames[:, :, :, 1].mean((1, 2)), 4 * np.arange(60), atol=AV1_TOL)
    back = ds.frames(CAMS[0], 1, [44, 3])  # after reading episode 3: seek backwards
    np.testing.assert_allclose(
        back.reshape(2, -1, 3).mean(1), [expected_rgb(1, 44, 0), expected_rgb(1, 3, 0)], atol=AV1_TOL
    )


def test_random_access_seeks_instead_of_decoding_from_the_start(ds):
    ds.frames(CAMS[2], 0, [0])
    reader = ds._reader(ds.episode(4).videos[CAMS[2]].path)
    before = reader.frames_decoded
    ds.frames(CAMS[2], 4, [30])  # frame 185 of the file; keyframes every 2 frames
    assert reader.frames_decoded - before <= 3


def test_stats_json_is_read(ds):
    stats = policy_stats(ds.stats, "action")
    assert set(stats) == {"min", "max", "q01", "q99", "mean", "std"}
    np.testing.assert_allclose(stats["min"], 0.1 * np.arange(14), atol=1e-6)
    np.testing.assert_allclose(stats["max"], 0.1 * np.arange(14) + 4 + 0.34, atol=1e-5)
    assert ds.stats[CAMS[0]]["mean"].shape == (3, 1, 1)
