import numpy as np
import pytest

from tvfdit.runtime.robot import (
    Episode,
    KinematicSimRobot,
    ReplayRobot,
    Robot,
    RobotDescription,
    aloha_description,
    playback_infer,
)


def test_aloha_description():
    d = aloha_description()
    assert d.action_dim == 14 and d.joint_names[0] == "left_waist" and d.joint_names[13] == "right_gripper"
    assert (
        d.joint_low[1] == -1.85005
        and d.joint_high[2] == 1.6057
        and (d.joint_low[6], d.joint_high[6]) == (0, 1)
    )
    assert d.max_delta[0] == pytest.approx(np.pi / 50) and d.control_hz == 50
    assert d.cameras == ("top", "left_wrist", "right_wrist")
    with pytest.raises(ValueError, match="home is outside the joint limits for"):
        RobotDescription("x", ("a",), (0.0,), (1.0,), (1.0,), home=(2.0,))
    with pytest.raises(ValueError, match="joint_low must be < joint_high"):
        RobotDescription("x", ("a",), (1.0,), (0.0,), (1.0,), home=(0.5,))


def test_sim_follows_commands_and_renders_joint_positions():
    robot = KinematicSimRobot(aloha_description(image_size=(32, 48)))
    assert isinstance(robot, Robot)
    robot.reset(seed=0)
    obs = robot.observe()
    assert obs["qpos"].shape == (14,) and obs["tick"] == 1 and robot.tick == 0
    assert {c: i.shape for c, i in obs["images"].items()} == {
        c: (32, 48, 3) for c in robot.description.cameras
    }
    target = obs["qpos"].copy()
    target[1] = 0.5  # move the left shoulder only
    for _ in range(50):  # 1 s at 50 Hz with tau = 50 ms: converged
        robot.act(target)
    after = robot.observe()
    assert after["tick"] == 2 and robot.tick == 50 and abs(after["qpos"][1] - 0.5) < 1e-3  # a new sample
    assert not np.array_equal(after["images"]["top"], obs["images"]["top"])  # the shoulder bar moved
    assert not np.array_equal(after["images"]["left_wrist"], obs["images"]["left_wrist"])
    np.testing.assert_array_equal(after["images"]["right_wrist"], obs["images"]["right_wrist"])  # other arm
    robot.reset(seed=0)
    np.testing.assert_array_equal(robot.observe()["qpos"], obs["qpos"])  # same seed, same start


def make_episode(n: int = 10) -> Episode:
    actions = np.arange(n * 14, dtype=np.float32).reshape(n, 14)
    images = {"top": np.arange(n, dtype=np.uint8)[:, None, None, None].repeat(8, 1).repeat(8, 2).repeat(3, 3)}
    return Episode(actions, images)


def test_replay_robot_plays_the_recording_open_loop(tmp_path):
    ep = make_episode()
    ep.save(tmp_path / "ep.npz")
    loaded = Episode.load(tmp_path / "ep.npz")
    np.testing.assert_array_equal(loaded.actions, ep.actions)
    robot = ReplayRobot(loaded)
    assert robot.description.cameras == ("top",) and robot.description.image_size == (8, 8)
    seen = []
    while not robot.done:
        obs = robot.observe()
        seen.append(int(obs["images"]["top"][0, 0, 0]))
        robot.act(obs["qpos"] * 0)
    assert seen == list(range(10)) and len(robot.commands) == 10
    last = robot.observe()
    assert robot.index == 10 and int(last["images"]["top"][0, 0, 0]) == 9  # the last frame repeats
    assert last["tick"] == 11  # every observation is a new sample
    with pytest.raises(ValueError, match="no 'actions' array"):
        np.savez(tmp_path / "bad.npz", x=np.zeros(3))
        Episode.load(tmp_path / "bad.npz")


def test_playback_infer_returns_recorded_actions_from_the_tick():
    ep = make_episode(10)
    infer = playback_infer(ep, chunk_size=4)
    np.testing.assert_array_equal(infer({"tick": 2}), ep.actions[2:6])
    np.testing.assert_array_equal(infer({"tick": 8}), ep.actions[[8, 9, 9, 9]])
