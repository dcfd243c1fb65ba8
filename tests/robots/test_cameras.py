"""Cameras: a video file and the generated pattern through the capture threads; a frozen, stopped or
ended camera is reported by name, never repeated; the config tables are checked."""

from __future__ import annotations

import itertools
import time

import numpy as np
import pytest

pytest.importorskip("cv2")

import cv2

from tvfdit.config import ConfigError
from tvfdit.robots.cameras import CameraConfig, CameraError, CameraSet, generated_tables

W, H = 64, 48  # the file's frames
N = 12


def _noise_frames(n: int) -> np.ndarray:
    """n RGB frames, each a flat colour (so a lossy codec keeps it) that differs from the others."""
    frames = np.zeros((n, H, W, 3), dtype=np.uint8)
    for i in range(n):
        frames[i] = (20 * i % 256, 255 - 20 * i, 100)
    return frames


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    path = tmp_path_factory.mktemp("cam") / "clip.avi"
    frames = _noise_frames(N)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (W, H))
    assert writer.isOpened()
    for f in frames:
        writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    writer.release()
    return path, frames


def _wait_frames(cams: CameraSet, n: int, timeout: float = 3.0) -> None:
    end = time.perf_counter() + timeout
    while min(s.frames for s in cams.status()) < n and time.perf_counter() < end:
        time.sleep(0.005)


def test_video_file_frames_come_resized_in_order_then_the_end_is_reported(video):
    path, frames = video
    cam = CameraConfig("cam_high", str(path), "top", fps=40.0)
    seen = {}
    # stale after 20 periods (0.5 s): a loaded 2-core machine stalls a capture thread for longer than 5
    with CameraSet([cam], image_size=(24, 32), stale_periods=20) as cams:
        cams.wait_ready()
        end = time.perf_counter() + 3.0
        while cams.status()[0].frames < N and time.perf_counter() < end:
            f = cams.read()["top"]
            seen[f.seq] = f
            time.sleep(0.002)
        assert cams.status()[0].frames == N  # every frame of the file, then no more
        assert set(seen) <= set(range(N)) and len(seen) >= N // 2  # polled: the newest one each time
        t = [seen[i].t_capture for i in sorted(seen)]
        assert all(b > a for a, b in itertools.pairwise(t))
        for i, f in seen.items():
            assert f.image.shape == (24, 32, 3) and f.image.dtype == np.uint8
            # RGB, not BGR: the colour of frame i (MJPG is lossy: a few levels)
            assert np.abs(f.image.astype(int).mean((0, 1)) - frames[i, 0, 0]).max() < 6
        time.sleep(0.8)  # the file has ended: more than 20 periods (0.5 s) without a frame
        with pytest.raises(CameraError, match=r"'cam_high' \(top\) is stale: no new frame"):
            cams.read()


def test_a_looping_file_keeps_delivering(video):
    path, _ = video
    with CameraSet(
        [CameraConfig("c", str(path), "top", fps=200.0, loop=True)], (16, 16), stale_periods=50
    ) as cams:
        _wait_frames(cams, 3 * N)
        assert cams.read()["top"].seq >= 3 * N - 1


def test_generated_cameras_at_their_rate_with_latest_frame_semantics():
    tables = generated_tables(fps=50.0, width=80, height=60)
    with CameraSet.from_config(tables, (30, 40), stale_periods=25) as cams:
        cams.wait_ready()
        time.sleep(0.6)
        a = cams.read()
        b = cams.read()  # no new frame in between: the same frame, told by its seq
        assert set(a) == {"top", "left_wrist", "right_wrist"}
        assert a["top"].seq == b["top"].seq and a["top"].image is b["top"].image
        time.sleep(0.05)
        c = cams.read()
        assert c["top"].seq > a["top"].seq and not np.array_equal(c["top"].image, a["top"].image)
        for s in cams.status():
            assert s.ok and 25 < s.fps < 60 and s.frames >= 15  # 50 fps; a loaded machine skips some
        assert c["top"].image.shape == (30, 40, 3)
        # each camera its own pattern
        assert not np.array_equal(c["top"].image, c["left_wrist"].image)


def test_a_frozen_camera_is_reported_not_repeated():
    cams = [
        CameraConfig("cam_high", "generated", "top", fps=100.0, width=32, height=32),
        CameraConfig(
            "cam_left_wrist", "generated", "left_wrist", fps=100.0, width=32, height=32, freeze_after=5
        ),
    ]
    with CameraSet(cams, (16, 16), frozen_frames=30, stale_periods=50) as cs:
        _wait_frames(cs, 8)
        cs.read()  # a few identical frames: not yet frozen
        _wait_frames(cs, 40)
        with pytest.raises(
            CameraError, match=r"'cam_left_wrist' \(left_wrist\) is frozen: its last \d+ frames are identical"
        ):
            cs.read()
        states = {s.policy_name: s.state for s in cs.status()}
        assert states == {"top": "ok", "left_wrist": "frozen"}


def test_a_camera_that_stops_is_reported_stale():
    cam = CameraConfig(
        "cam_right_wrist", "generated", "right_wrist", fps=100.0, width=16, height=16, stop_after=5
    )
    with CameraSet([cam], (16, 16), stale_periods=5) as cs:
        _wait_frames(cs, 5)
        time.sleep(0.1)  # 10 periods without a frame
        with pytest.raises(CameraError, match="is stale: no new frame for"):
            cs.read()
        assert cs.status()[0].frames == 5


def test_a_device_that_cannot_be_opened_fails_with_the_fix():
    cam = CameraConfig("cam_high", "/dev/video99", "top")
    with (
        CameraSet([cam], (16, 16)) as cs,
        pytest.raises(CameraError, match=r"cannot open source '/dev/video99'.*v4l2-ctl"),
    ):
        cs.wait_ready(timeout_s=2.0)


def test_config_tables_are_checked():
    with pytest.raises(ConfigError, match=r"unknown keys \['fsp'\].*Did you mean 'fps'"):
        CameraConfig.from_table("cam", {"source": 0, "policy_name": "top", "fsp": 30})
    with pytest.raises(ConfigError, match=r"policy_name='left_wirst'.*Did you mean 'left_wrist'"):
        CameraConfig.from_table("cam", {"source": 0, "policy_name": "left_wirst"})
    with pytest.raises(ConfigError, match=r"lacks \['policy_name'\]"):
        CameraConfig.from_table("cam", {"source": 0})
    with pytest.raises(ConfigError, match="nor an existing video file"):
        CameraConfig.from_table("cam", {"source": "missing.mp4", "policy_name": "top"})
    with pytest.raises(ConfigError, match="apply to source = 'generated' only"):
        CameraConfig.from_table("cam", {"source": 0, "policy_name": "top", "freeze_after": 3})
    with pytest.raises(ConfigError, match=r"fps=.30. must be of type int or float"):
        CameraConfig.from_table("cam", {"source": 0, "policy_name": "top", "fps": "30"})
    with pytest.raises(ConfigError, match=r"loop=1 must be of type bool"):
        CameraConfig.from_table("cam", {"source": 0, "policy_name": "top", "loop": 1})
    a = CameraConfig("a", "generated", "top")
    b = CameraConfig("b", "generated", "top")
    with pytest.raises(ConfigError, match=r"\[cameras.b\] and \[cameras.a\] both feed policy camera 'top'"):
        CameraSet([a, b])
    assert (
        CameraConfig("d", 2, "top").kind == "device"
        and CameraConfig("d", "/dev/video2", "top").kind == "device"
    )
