"""The recorder (on a numpy teleop source; 10 s on the emulated CobotMagic: test_record_cobotmagic.py):
a recording at 50 Hz reads back with the followers' joints as the state and the
leaders' as the action; keys keep and discard; a run that fails or is killed mid-episode keeps the
finished episodes, and a rerun appends."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from tvfdit.config import ConfigError
from tvfdit.data.lerobot_v3 import LeRobotV3Dataset
from tvfdit.robots.record_ui import Phase
from tvfdit.robots.recorder import Recorder, RecorderConfig
from tvfdit.robots.staging import CAMERA_KEYS, staged_episodes

from .teleop_fakes import FakeTeleop, InjectedFault

HERE = Path(__file__).parent


def _config(root: Path, episodes: int, seconds: float, **kw) -> RecorderConfig:
    kw = {"auto": True, "realtime": False, "display": False, **kw}
    return RecorderConfig(root / "ds", "pick up the tube", episodes, max_episode_s=seconds, **kw)


def test_camera_keys_are_the_data_layers():
    from tvfdit.data.windows import ALOHA_CAMERAS

    assert dict(ALOHA_CAMERAS) == CAMERA_KEYS


def test_three_seconds_at_50_hz_with_three_cameras_read_back(tmp_path):
    cv2 = pytest.importorskip("cv2")
    del cv2
    from tvfdit.robots.cameras import CameraSet, generated_tables

    # 0.5 s before a camera counts as stale: a loaded 2-core machine stalls the capture threads longer than 5 periods
    with CameraSet.from_config(
        generated_tables(fps=30.0, width=64, height=48), (16, 16), stale_periods=15
    ) as cams:
        cams.wait_ready()
        source = FakeTeleop(size=16, cameras=cams)
        config = _config(tmp_path, 1, 3.0, realtime=True)
        summary = Recorder(source, config, cameras=cams).run()
    timing = summary.episodes[0]
    assert timing.ticks + timing.missed == 150  # 3 s of 50 Hz slots
    assert summary.total_episodes == 1 and source.stopped
    ds = LeRobotV3Dataset(config.dataset)
    assert ds.fps == 50 and ds.num_episodes == 1 and ds.num_frames == timing.ticks
    assert set(ds.camera_keys) == set(CAMERA_KEYS.values())
    log = source.logs[1]
    assert len(log) == timing.ticks
    np.testing.assert_array_equal(ds.episode_column("observation.state", 0), np.stack([q for q, _ in log]))
    np.testing.assert_array_equal(ds.episode_column("action", 0), np.stack([a for _, a in log]))
    assert ds.frame_task(0, 0) == "pick up the tube"
    # 30 fps cameras at 50 Hz: about 2 ticks in 5 see no new frame, and then the frame is the same one
    for cam, repeated in timing.repeated_frames.items():
        assert 0.15 * timing.ticks < repeated < 0.65 * timing.ticks, (cam, repeated)
    frames = ds.frames("observation.images.cam_high", 0, range(timing.ticks))
    assert frames.shape == (timing.ticks, 16, 16, 3)
    info = json.loads((config.dataset / "meta" / "info.json").read_text())
    assert info["tvfdit"]["episodes"][0]["ticks"] == timing.ticks
    assert np.isfinite(timing.period_error_p99_ms) and timing.period_error_p50_ms < 20.0


def test_images_state_and_action_per_tick(tmp_path):
    source = FakeTeleop(size=16)
    config = _config(tmp_path, 2, 0.4)
    summary = Recorder(source, config).run()
    assert summary.kept == [0, 1] and summary.total_episodes == 2
    ds = LeRobotV3Dataset(config.dataset)
    assert [ds.episode(e).length for e in (0, 1)] == [20, 20]
    for ep in (0, 1):
        log = source.logs[ep + 1]
        np.testing.assert_array_equal(ds.episode_column("action", ep), np.stack([a for _, a in log]))
        np.testing.assert_array_equal(
            ds.episode_column("observation.state", ep), np.stack([q for q, _ in log])
        )
        grey = ds.frames("observation.images.cam_left_wrist", ep, range(20)).astype(int).mean((1, 2, 3))
        np.testing.assert_allclose(grey, (40 + 5 * np.arange(20)) % 200 + 20, atol=3)
    # the episodes differ (the fake's leader is phase-shifted per reset) and the seeds are seed + index
    assert not np.allclose(ds.episode_column("action", 0), ds.episode_column("action", 1))
    assert source.seed == 1


def test_keys_start_stop_discard_keep(tmp_path):
    script = {0: " ", 10: " ", 12: "d", 13: " ", 30: "k"}
    tick = [0]

    def keys() -> list[str]:
        k = script.get(tick[0], "")
        tick[0] += 1
        return list(k)

    phases = []
    source = FakeTeleop()
    config = _config(tmp_path, 1, None, auto=False)
    summary = Recorder(source, config, keys=keys, on_tick=lambda k, p: phases.append(p)).run()
    assert summary.discarded == 1 and summary.kept == [0]
    ds = LeRobotV3Dataset(config.dataset)
    assert ds.num_episodes == 1 and ds.episode(0).length == 17  # ticks 13..29
    np.testing.assert_array_equal(ds.episode_column("action", 0), np.stack([a for _, a in source.logs[2]]))
    assert phases[:2] == [Phase.RECORDING, Phase.RECORDING] and phases[10] == Phase.REVIEW
    assert phases[12] == Phase.IDLE and phases[13] == Phase.RECORDING


def test_a_fault_mid_episode_keeps_the_finished_ones_and_the_one_in_progress_and_a_rerun_appends(tmp_path):
    config = _config(tmp_path, 3, 0.2)
    rec = Recorder(FakeTeleop(fail_at=(2, 4)), config)  # the second episode fails at its tick 4
    with pytest.raises(InjectedFault):
        rec.run()
    assert rec.summary.total_episodes == 2 and rec.summary.kept == [0, 1] and rec.summary.interrupted == 1
    first = LeRobotV3Dataset(config.dataset)
    assert first.num_episodes == 2 and first.episode(0).length == 10 and 0 < first.episode(1).length < 10
    timing = json.loads((config.dataset / "meta" / "info.json").read_text())["tvfdit"]["episodes"]
    assert timing[0]["interrupted"] is None and timing[1]["interrupted"].startswith("InjectedFault")
    before = first.episode_column("action", 0).copy()
    assert staged_episodes(config.staging) == [0, 1]

    rerun = FakeTeleop()
    summary = Recorder(rerun, _config(tmp_path, 2, 0.1)).run()
    assert summary.kept == [2, 3] and summary.total_episodes == 4 and summary.interrupted is None
    ds = LeRobotV3Dataset(config.dataset)
    assert [ds.episode(e).length for e in (0, 2, 3)] == [10, 5, 5]
    np.testing.assert_array_equal(ds.episode_column("action", 0), before)
    np.testing.assert_array_equal(ds.episode_column("action", 3), np.stack([a for _, a in rerun.logs[2]]))
    assert rerun.seed == 3  # the appended episodes continue the dataset's seeds


def test_a_killed_recording_keeps_the_staged_episode(tmp_path):
    staged = tmp_path / "ds.staging" / "episode_000000.npz"
    code = textwrap.dedent(f"""
        import sys; sys.path.insert(0, {str(HERE)!r})
        from pathlib import Path
        from teleop_fakes import FakeTeleop
        from tvfdit.robots.recorder import Recorder, RecorderConfig
        c = RecorderConfig(Path({str(tmp_path)!r}) / "ds", "t", 2, max_episode_s=0.2, auto=True, realtime=False, display=False)
        Recorder(FakeTeleop(fail_at=(2, 3), kill_when=Path({str(staged)!r})), c).run()
    """)
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == -9, p.stderr  # SIGKILL mid-episode: no cleanup ran
    assert staged.exists() and not (tmp_path / "ds").exists()
    summary = Recorder(FakeTeleop(), _config(tmp_path, 1, 0.2)).run()
    assert summary.kept == [1] and summary.total_episodes == 2
    assert LeRobotV3Dataset(tmp_path / "ds").num_episodes == 2


def test_appending_with_other_settings_or_without_the_staging_folder_is_refused(tmp_path):
    Recorder(FakeTeleop(size=16), _config(tmp_path, 1, 0.1)).run()
    with pytest.raises(ConfigError, match=r"cannot append .*'image_size': \(\[16, 16\], \[32, 32\]\)"):
        Recorder(FakeTeleop(size=32), _config(tmp_path, 1, 0.1)).run()
    import shutil

    shutil.rmtree(tmp_path / "ds.staging")
    with pytest.raises(FileExistsError, match="holds a dataset but not its staging folder"):
        Recorder(FakeTeleop(size=16), _config(tmp_path, 1, 0.1)).run()


def test_config_is_checked(tmp_path):
    with pytest.raises(ConfigError, match=r"auto mode .* needs an episode length"):
        RecorderConfig(tmp_path / "ds", "t", 1, auto=True)
    with pytest.raises(ConfigError, match="task is empty"):
        RecorderConfig(tmp_path / "ds", " ", 1)
    with pytest.raises(ConfigError, match="episodes=0"):
        RecorderConfig(tmp_path / "ds", "t", 0)


def test_a_camera_that_stops_mid_recording_ends_it_keeping_the_finished_episodes(tmp_path):
    pytest.importorskip("cv2")
    from tvfdit.robots.cameras import CameraConfig, CameraError, CameraSet

    cams = [CameraConfig(n, "generated", p, fps=50.0, width=32, height=32, stop_after=75 if p == "top" else None)
            for n, p in (("cam_high", "top"), ("cam_l", "left_wrist"), ("cam_r", "right_wrist"))]  # fmt: skip
    with CameraSet(cams, (16, 16), stale_periods=25) as cs:  # 0.5 s: a loaded machine stalls threads
        cs.wait_ready()
        rec = Recorder(FakeTeleop(size=16, cameras=cs), _config(tmp_path, 20, 0.3, realtime=True), cameras=cs)
        with pytest.raises(CameraError, match=r"'cam_high' \(top\) is stale"):
            rec.run()
    n = rec.summary.total_episodes
    assert 1 <= n < 20 and n == len(rec.summary.kept)
    assert LeRobotV3Dataset(tmp_path / "ds").num_episodes == n


def test_the_e_key_calls_the_estop_and_ends_the_session_keeping_what_was_kept(tmp_path):
    script = {0: " ", 5: "k", 6: " ", 9: "e"}
    tick = [0]

    def keys() -> list[str]:
        tick[0] += 1
        return list(script.get(tick[0] - 1, ""))

    calls = []
    source = FakeTeleop()
    rec = Recorder(
        source, _config(tmp_path, 5, None, auto=False), keys=keys, estop=lambda: calls.append(tick[0])
    )
    summary = rec.run()
    assert calls == [10] and summary.kept == [0] and summary.discarded == 1 and source.stopped
    assert len(source.logs[2]) == 3  # ticks 6, 7, 8: the e-stop came before tick 9 commanded anything
    assert LeRobotV3Dataset(tmp_path / "ds").episode(0).length == 5


def test_request_stop_ends_the_session_from_another_thread(tmp_path):
    source = FakeTeleop()
    rec = Recorder(source, _config(tmp_path, 3, 0.1), on_tick=lambda k, p: k == 7 and rec.request_stop())
    summary = rec.run()
    assert summary.kept == [0] and summary.discarded == 1  # episode 1 was under way at tick 8


def test_a_session_that_keeps_nothing_new_leaves_the_dataset_as_it_is(tmp_path):
    Recorder(FakeTeleop(), _config(tmp_path, 1, 0.1)).run()
    video = next((tmp_path / "ds" / "videos").rglob("*.mp4"))
    before = video.stat().st_mtime_ns, video.stat().st_ino
    summary = Recorder(FakeTeleop(), _config(tmp_path, 1, None, auto=False), keys=lambda: ["q"]).run()
    assert summary.kept == [] and summary.total_episodes == 1
    assert (video.stat().st_mtime_ns, video.stat().st_ino) == before  # not rebuilt
    info = json.loads((tmp_path / "ds" / "meta" / "info.json").read_text())
    assert info["tvfdit"]["staged"] == [0]


def test_slots_missed_at_the_end_of_an_episode_do_not_lengthen_it(tmp_path):
    import time

    class Slow(FakeTeleop):
        def teleop_step(self):
            if self.t == 8:
                time.sleep(0.07)  # tick 8 of a 10-slot episode overruns by 3 slots
            return super().teleop_step()

    summary = Recorder(Slow(), _config(tmp_path, 1, 0.2, realtime=True)).run()
    ep = summary.episodes[0]
    assert ep.ticks + ep.missed == 10  # without the clamp: 12 or 13
    assert summary.missed >= 2  # (a loaded machine may miss other slots before tick 8)
