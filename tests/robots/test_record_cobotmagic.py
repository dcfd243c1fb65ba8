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
    # a loaded CI machine can starve the emulated firmware's threads for longer than the robot's 0.1 s
    config = dataclasses.replace(load_config(EXAMPLE), feedback_timeout_s=0.5)
    cams = CameraSet.from_config(generated_tables(fps=30.0, width=160, height=120), (32, 32)).start()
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
    assert ep.ticks + ep.missed == 500 and ep.ticks >= 450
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
        assert 20 <= c["frames"] <= 40 and c["dropped"] >= 0 and 0.2 < c["repeated_share"] < 0.6
    e = r["period_error_ms"]
    assert 0 <= e["p50"] <= e["p99"] <= e["max"]
