"""Recording on the emulated CobotMagic (the real piper_sdk on python-can's virtual bus, emulated
firmware) with three generated OpenCV-path cameras: 10 s at 50 Hz read back through LeRobotV3Dataset
with the followers' measured joints as the state and the leaders' as the action; ``tvfdit bench robot``."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

pytest.importorskip("piper_sdk")
pytest.importorskip("can")
pytest.importorskip("cv2")

from tvfdit.cli import main
from tvfdit.data.lerobot_v3 import LeRobotV3Dataset
from tvfdit.robots.cameras import CameraSet, generated_tables
from tvfdit.robots.cobotmagic.config import EXAMPLE, load_config
from tvfdit.robots.cobotmagic.driver import CobotMagic
from tvfdit.robots.recorder import Recorder, RecorderConfig

ARM_JOINTS = np.r_[0:6, 7:13]


class _Logged:
    """The robot as the recorder sees it, with what each call returned kept."""

    def __init__(self, robot: CobotMagic) -> None:
        self.robot, self.description = robot, robot.description
        self.states: list[np.ndarray] = []
        self.actions: list[np.ndarray] = []

    def observe(self):
        obs = self.robot.observe()
        self.states.append(obs["qpos"].astype(np.float32))
        return obs

    def teleop_step(self):
        a = self.robot.teleop_step()
        self.actions.append(np.asarray(a, np.float32))
        return a

    def reset(self, seed=None):
        raise AssertionError("a CobotMagic recording does not reset (home) between episodes")

    def stop(self):
        self.robot.stop()


def test_ten_seconds_on_the_emulated_cobotmagic_read_back(tmp_path):
    # a loaded CI machine can starve the emulated firmware's and the cameras' threads for longer than
    # the robot's 0.1 s and 5 frame periods
    config = dataclasses.replace(load_config(EXAMPLE), feedback_timeout_s=0.5)
    tables = generated_tables(fps=30.0, width=160, height=120)
    cams = CameraSet.from_config(tables, (32, 32), stale_periods=15).start()  # 0.5 s, as the watchdog
    robot = None
    try:
        cams.wait_ready()
        robot = CobotMagic.emulated(config, cameras=cams)
        source = _Logged(robot)
        rc = RecorderConfig(tmp_path / "ds", "pick up the tube", 1, max_episode_s=10.0, auto=True,
                            display=False, reset_episodes=False)  # fmt: skip
        summary = Recorder(source, rc, cameras=cams).run()
    finally:
        if robot is not None:
            robot.close()
        cams.close()
    ep = summary.episodes[0]
    assert ep.ticks + ep.missed == 500 and ep.ticks >= 400  # a loaded 2-core machine misses some slots
    ds = LeRobotV3Dataset(rc.dataset)
    assert ds.num_episodes == 1 and ds.num_frames == ep.ticks and ds.fps == 50
    assert ds.info["robot_type"] == "cobotmagic"
    state, action = ds.episode_column("observation.state", 0), ds.episode_column("action", 0)
    # the recorded ticks are the ticks of the episode: every observe/teleop_step pair, in order
    np.testing.assert_array_equal(state, np.stack(source.states[-ep.ticks :]))
    np.testing.assert_array_equal(action, np.stack(source.actions[-ep.ticks :]))
    # the action is the leaders' (the emulator's slow sines: joints within 0.2 rad of their range's middle),
    # the state the followers', which follow them with a lag
    from tvfdit.robots.cobotmagic.piper import JOINT_HIGH, JOINT_LOW

    mid = np.tile((np.asarray(JOINT_LOW) + np.asarray(JOINT_HIGH)) / 2, 2)
    assert np.abs(action[:, ARM_JOINTS] - mid).max() <= 0.2 + 1e-3
    assert np.ptp(action[:, ARM_JOINTS], axis=0).min() > 0.1  # the leaders moved
    late = slice(len(state) // 2, None)
    gap = np.abs(state[late][:, ARM_JOINTS] - action[late][:, ARM_JOINTS])
    assert np.median(gap) < 0.05 and gap.max() > 0  # followers close behind, not a copy of the action
    names = ds.features["observation.state"]["names"]
    assert names[0] == "left_joint1" and names[13] == "right_gripper"
    frames = ds.frames("observation.images.cam_right_wrist", 0, [0, ep.ticks - 1])
    assert frames.shape == (2, 32, 32, 3)


def test_bench_robot_json(capsys):
    # a 0.5 s watchdog, as the driver's tests use: a loaded 2-core machine stalls the emulated arms for longer
    assert (
        main(
            [
                "bench",
                "robot",
                "--seconds",
                "1",
                "--image-size",
                "32",
                "--feedback-timeout-s",
                "0.5",
                "--json",
            ]
        )
        == 0
    )
    r = json.loads(capsys.readouterr().out)
    assert r["ticks"] + r["missed"] == 50 and r["arms"] == 4 and r["feedback_timeout_s"] == 0.5
    assert set(r["cameras"]) == {"top", "left_wrist", "right_wrist"}
    for c in r["cameras"].values():
        assert (
            10 <= c["frames"] <= 40 and c["dropped"] >= 0 and 0.1 < c["repeated_share"] < 0.8
        )  # 30 fps: 0.4
    e, age = r["period_error_ms"], r["feedback_age_ms"]
    assert 0 <= e["p50"] <= e["p99"] <= e["max"]
    assert 0 < age["p50"] <= age["p99"] <= age["max"] < 1e3 * r["feedback_timeout_s"] + 1e3


def _emulated_toml(tmp_path):
    """The example robot.toml with a 0.5 s watchdog (a loaded machine) and three generated cameras."""
    text = EXAMPLE.read_text().replace("feedback_timeout_s = 0.1", "feedback_timeout_s = 0.5")
    head = text[: text.index("[cameras.")]
    tables = "".join(
        f'[cameras.{n}]\nsource = "generated"\npolicy_name = "{p}"\nfps = 30\nwidth = 64\nheight = 48\n'
        for n, p in (
            ("cam_high", "top"),
            ("cam_left_wrist", "left_wrist"),
            ("cam_right_wrist", "right_wrist"),
        )
    )
    toml = tmp_path / "robot.toml"
    toml.write_text(head + tables)
    return toml


def test_record_cli_on_the_emulated_robot_stops_with_one_line_when_feedback_stops(
    tmp_path, capsys, monkeypatch
):
    """``--config`` (its watchdog; the cameras are generated); a follower's feedback stops after the
    first episode: the run ends with exit 1, the fault on one line, and the kept episode in the dataset."""
    import threading

    toml = _emulated_toml(tmp_path)
    made = []
    real = CobotMagic.emulated.__func__

    def emulated(cls, config=None, cameras=None, **kw):
        robot = real(cls, config, cameras, **kw)
        made.append(robot)
        return robot

    monkeypatch.setattr(CobotMagic, "emulated", classmethod(emulated))
    ds_dir = tmp_path / "ds"

    def pause_after_first_episode() -> None:  # the first episode is staged: then the feedback stops
        while not (tmp_path / "ds.staging" / "episode_000000.npz").exists():
            threading.Event().wait(0.02)
        made[0].emulators["left_follower"].feedback_paused.set()

    threading.Thread(target=pause_after_first_episode, daemon=True).start()
    argv = ["record", "--robot", "cobotmagic-emulated", "--config", str(toml), "--task", "pick up the tube",
            "--episodes", "5", "--dataset", str(ds_dir), "--no-keys", "--episode-seconds", "0.5",
            "--image-size", "32", "--no-display"]  # fmt: skip
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert "error: FeedbackTimeout: follower arm on 'can_left" in err
    ds = LeRobotV3Dataset(ds_dir)
    assert 1 <= ds.num_episodes < 5 and f"holds the {ds.num_episodes} episodes kept" in err
    assert (
        ds.episode(0).length
        + json.loads((ds_dir / "meta" / "info.json").read_text())["tvfdit"]["episodes"][0]["missed"]
        == 25
    )


def test_record_on_the_emulated_robot_never_opens_the_configs_cameras(tmp_path, capsys):
    """As ``tvfdit run``'s emulated robot: generated cameras, whatever ``--config``'s [cameras] name
    (here devices that do not exist, which would fail to open)."""
    toml = _emulated_toml(tmp_path)
    toml.write_text(toml.read_text().replace('source = "generated"', 'source = "/dev/tvfdit-no-such-camera"'))
    ds_dir = tmp_path / "ds"
    argv = ["record", "--robot", "cobotmagic-emulated", "--config", str(toml), "--task", "pick up the tube",
            "--episodes", "1", "--dataset", str(ds_dir), "--no-keys", "--episode-seconds", "0.3",
            "--image-size", "32", "--no-display"]  # fmt: skip
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert f"the [cameras] of {toml} are not opened" in err
    ds = LeRobotV3Dataset(ds_dir)
    assert ds.num_episodes == 1 and sorted(ds.camera_keys) == sorted(
        f"observation.images.{n}" for n in generated_tables()
    )


def test_record_on_the_robot_without_its_can_ports_names_the_bring_up(tmp_path, capsys):
    toml = tmp_path / "robot.toml"
    toml.write_text(EXAMPLE.read_text().replace('"can_left"', '"tvfdit_none0"'))
    argv = ["record", "--robot", "cobotmagic", "--config", str(toml), "--task", "t", "--episodes", "1",
            "--dataset", str(tmp_path / "ds")]  # fmt: skip
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "CAN port 'tvfdit_none0' does not exist" in err and "ip link set tvfdit_none0 up type can" in err
    assert not (tmp_path / "ds.staging").exists()
    assert (
        main(
            [
                "record",
                "--robot",
                "cobotmagic",
                "--task",
                "t",
                "--episodes",
                "1",
                "--dataset",
                str(tmp_path / "d"),
            ]
        )
        == 2
    )
    assert "needs --config robot.toml" in capsys.readouterr().err


def test_sigint_while_recording_is_the_estop_and_keeps_the_finished_episodes(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    ds_dir = tmp_path / "ds"
    argv = ["record", "--robot", "cobotmagic-emulated", "--config", str(_emulated_toml(tmp_path)), "--task", "t",
            "--episodes", "20", "--dataset", str(ds_dir), "--no-keys", "--episode-seconds", "0.5",
            "--image-size", "32", "--no-display"]  # fmt: skip
    p = subprocess.Popen([sys.executable, "-m", "tvfdit", *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)  # fmt: skip
    staged = tmp_path / "ds.staging" / "episode_000001.npz"
    end = time.monotonic() + 120
    while not staged.exists() and p.poll() is None and time.monotonic() < end:
        time.sleep(0.05)
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=120)
    assert p.returncode == 130, err
    assert "emergency stop (SIGINT): the arms hold their position" in err
    n = LeRobotV3Dataset(ds_dir).num_episodes
    assert 2 <= n < 20 and f"now holds {n} episodes" in out


def test_a_watchdog_trip_mid_episode_keeps_the_finished_episodes_and_the_one_in_progress(
    tmp_path, capsys, monkeypatch
):
    """A follower's feedback stops 0.4 s into the second episode: the command ends with exit 1 and the
    fault on one line; the dataset holds the first episode whole and the second as far as it was
    recorded, marked interrupted by the FeedbackTimeout in meta/info.json."""
    import threading
    import time

    toml = _emulated_toml(tmp_path)
    made = []
    real = CobotMagic.emulated.__func__

    def emulated(cls, config=None, cameras=None, **kw):
        made.append(real(cls, config, cameras, **kw))
        return made[-1]

    monkeypatch.setattr(CobotMagic, "emulated", classmethod(emulated))
    ds_dir = tmp_path / "ds"

    def pause_in_second_episode() -> None:
        while not (tmp_path / "ds.staging" / "episode_000000.npz").exists():
            time.sleep(0.02)
        time.sleep(0.4)
        made[0].emulators["left_follower"].feedback_paused.set()

    threading.Thread(target=pause_in_second_episode, daemon=True).start()
    argv = ["record", "--robot", "cobotmagic-emulated", "--config", str(toml), "--task", "pick up the tube",
            "--episodes", "3", "--dataset", str(ds_dir), "--no-keys", "--episode-seconds", "2",
            "--image-size", "32", "--no-display"]  # fmt: skip
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert "error: FeedbackTimeout: follower arm on 'can_left" in err
    assert "with episode 1 as far as it was recorded" in err
    ds = LeRobotV3Dataset(ds_dir)
    assert ds.num_episodes == 2
    episodes = json.loads((ds_dir / "meta" / "info.json").read_text())["tvfdit"]["episodes"]
    assert episodes[0]["interrupted"] is None and episodes[0]["ticks"] + episodes[0]["missed"] == 100
    assert episodes[1]["interrupted"].startswith("FeedbackTimeout: follower arm on 'can_left")
    assert 0 < ds.episode(1).length == episodes[1]["ticks"] < 100
