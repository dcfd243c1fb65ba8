"""The CobotMagic driver on emulated Pipers: the real piper_sdk on python-can's virtual bus, an
emulated firmware behind it (tvfdit.robots.cobotmagic.emulator)."""

import dataclasses
import threading
import time

import numpy as np
import pytest

from tvfdit.robots.cobotmagic.config import EXAMPLE, load_config
from tvfdit.robots.cobotmagic.driver import (
    ArmNotEnabledError,
    CanPortError,
    EStopActive,
    FeedbackTimeout,
    PiperArm,
    check_can_port,
)
from tvfdit.robots.cobotmagic.emulator import (
    PiperEmulator,
    SyntheticCameras,
    emulated_cobotmagic,
    unique_channel,
)
from tvfdit.robots.cobotmagic.piper import MILLIDEG_PER_RAD

# a watchdog of 0.5 s: on a shared 2-core machine the threads can stall for 0.1 s (the example's)
CONFIG = dataclasses.replace(load_config(EXAMPLE), feedback_timeout_s=0.5)
HOME = np.asarray(CONFIG.home, np.float32)
RATE = (
    100.0  # Hz of the emulated firmware: half the real 200 Hz, half the CPU (4 arms at 200 Hz: 0.4-0.8 core)
)


@pytest.fixture
def robot():
    r = emulated_cobotmagic(CONFIG, SyntheticCameras(image_size=(32, 32)), start=CONFIG.home, rate_hz=RATE)
    yield r
    r.close()


def emulator_q(robot, arm="left_follower"):
    return robot.emulators[arm].joints_rad()


def test_observe_reads_both_followers_at_50_hz_or_more_with_timestamps(robot):
    obs = robot.observe()
    assert obs["qpos"].shape == (14,) and obs["qpos"].dtype == np.float32
    np.testing.assert_allclose(obs["qpos"][:6], HOME[:6], atol=1e-3)
    assert set(obs["images"]) == {"top", "left_wrist", "right_wrist"} and obs["images"]["top"].shape == (
        32,
        32,
        3,
    )
    stamps = set()
    t_end = time.time() + 1.0
    while time.time() < t_end:
        stamps.add(robot.observe()["t_feedback"])
        time.sleep(0.002)
    assert len(stamps) >= 50  # fresh feedback at >= 50 Hz (the emulator sends at RATE, if the CPU lets it)
    assert sorted(stamps) == sorted(stamps, key=float) and np.diff(sorted(stamps)).max() < 0.1
    assert max(stamps) > time.time() - 0.05


def test_act_moves_the_arm_through_the_sdk_frames(robot):
    target = HOME.copy()
    target[0], target[6], target[7 + 3] = 0.3, 1.0, -0.2
    for _ in range(30):
        robot.act(target)
        time.sleep(0.02)
    time.sleep(0.2)
    q = robot.observe()["qpos"]
    np.testing.assert_allclose(q, target, atol=0.01)
    np.testing.assert_allclose(emulator_q(robot)[0], 0.3, atol=0.01)  # the firmware's own state
    assert robot.emulators["left_follower"].gripper == pytest.approx(70000, abs=700)


def test_watchdog_fires_when_feedback_stops(robot):
    robot.observe()
    robot.emulators["right_follower"].feedback_paused.set()
    time.sleep(CONFIG.feedback_timeout_s + 0.1)
    with pytest.raises(
        FeedbackTimeout, match=r"follower arm on 'can_right@emulated\d+'.*feedback_timeout_s = 0.5"
    ):
        robot.observe()
    robot.emulators["right_follower"].feedback_paused.clear()
    time.sleep(0.05)
    assert robot.observe()["qpos"].shape == (14,)  # it recovers with the feedback


def test_the_emulated_watchdog_allows_a_starved_firmware_thread_but_not_stopped_feedback():
    """The example's 0.1 s watchdog. A firmware thread that cannot run for 0.3 s (its host starved it;
    here it is held inside a cycle) is no fault of the emulated arm: its feedback passes; a firmware
    that runs but sends nothing is the arm's fault, as on the robot."""
    config = load_config(EXAMPLE)
    robot = emulated_cobotmagic(config, home=False, rate_hz=RATE)
    try:
        emu, arm = robot.emulators["left_follower"], robot.arms["left_follower"]
        held, inside = threading.Event(), threading.Event()
        send = emu._send_feedback

        def starved() -> None:
            inside.set()
            held.wait()  # the thread is held here, as the scheduler would hold it
            send()

        emu._send_feedback = starved
        inside.wait(5)
        time.sleep(3 * config.feedback_timeout_s)
        assert emu.stall_s() > 2 * config.feedback_timeout_s
        assert arm.read_fresh().stamp > 0  # older than 0.1 s, within the starved time
        emu._send_feedback = send
        held.set()
        time.sleep(0.05)
        assert emu.stall_s() > 0  # the last quarter second still counts: the frames were late
        end = time.monotonic() + 10
        while emu.stall_s() >= config.feedback_timeout_s and time.monotonic() < end:
            time.sleep(0.02)  # a quarter second of cycles on time
        emu.feedback_paused.set()
        time.sleep(3 * config.feedback_timeout_s)
        with pytest.raises(FeedbackTimeout, match=r"follower arm on 'can_left@emulated\d+'"):
            arm.read_fresh()
    finally:
        robot.close()


def test_emergency_stop_holds_at_once_and_refuses_commands_until_reset(robot):
    target = HOME.copy()
    target[0] = 1.5
    for _ in range(10):  # moving at the 3 rad/s bound
        robot.act(target)
        time.sleep(0.02)
    robot.estop()
    q_stop = emulator_q(robot)[0]
    time.sleep(0.3)
    q_after = emulator_q(robot)[0]
    # stopped within a tick (0.06 rad at 3 rad/s: the hold is the measured position, a few ms old), not at 1.5
    assert 0.2 < q_stop < 1.0 and abs(q_after - q_stop) < 0.06
    assert all(robot.emulators["left_follower"].enabled)  # holding: the motors stay on
    with pytest.raises(EStopActive, match="reset"):
        robot.act(target)
    time.sleep(0.2)
    assert abs(emulator_q(robot)[0] - q_after) < 1e-3  # still holding
    robot.reset()  # re-enable and home
    np.testing.assert_allclose(robot.observe()["qpos"][:6], HOME[:6], atol=0.03)
    robot.act(HOME)


def test_damped_emergency_stop_uses_the_firmware_stop():
    config = dataclasses.replace(CONFIG, estop="damped")
    r = emulated_cobotmagic(config, start=config.home, rate_hz=RATE)
    try:
        r.estop()
        time.sleep(0.05)
        emu = r.emulators["left_follower"]
        assert emu.estopped and [c.values[0] for c in emu.commands if c.can_id == 0x150] == [0x01]
        with pytest.raises(EStopActive):
            r.act(HOME)
        emu.q[1] -= 0.15 * MILLIDEG_PER_RAD  # the arm sank after the firmware's stop (not emulated)
        time.sleep(0.05)
        n = len(emu.commands)
        r.reset()  # EmergencyStop(0x02), then enable again, then home from where the arm is
        assert not emu.estopped and all(emu.enabled)
        assert r.arms["left_follower"].sdk.GetArmStatus().arm_status.arm_status == 0x00
        end = (
            time.monotonic() + 5
        )  # a loaded machine: the firmware's thread may not have read the last frame yet
        while abs(emu.target[1] - HOME[1] * MILLIDEG_PER_RAD) >= 1 and time.monotonic() < end:
            time.sleep(0.01)
        homing = [c.values[1] for c in list(emu.commands)[n:] if c.can_id == 0x155]  # joint 2
        sank = (HOME[1] - 0.15) * MILLIDEG_PER_RAD
        step = 0.5 / 50 * MILLIDEG_PER_RAD  # home.max_speed 0.5 rad/s per 50 Hz tick
        assert abs(homing[0] - sank) <= step + 1  # from the sunk position, not back at once
        assert abs(homing[-1] - HOME[1] * MILLIDEG_PER_RAD) < 1 and len(homing) > 12  # ramped home
    finally:
        r.close()


def test_teleop_follows_the_leaders(robot):
    for _ in range(60):
        action = robot.teleop_step()
        t_action = time.monotonic()
        time.sleep(0.02)
    assert action.shape == (14,)
    leader = robot.leader_action()
    # the leaders' sines move at most 0.5 per second (the gripper's): the action is the leaders'
    # reading, up to their motion since then and 0.1 s of feedback age
    gap = time.monotonic() - t_action
    assert np.abs(leader - action).max() < 0.5 * (gap + 0.1) + 0.01
    deadline = time.monotonic() + 3.0  # the followers get there (first-order, however slow the machine)
    while np.abs(robot.observe()["qpos"] - action).max() > 0.01 and time.monotonic() < deadline:
        time.sleep(0.02)
    np.testing.assert_allclose(robot.observe()["qpos"], action, atol=0.01)


def test_a_missing_can_port_says_how_to_bring_it_up(tmp_path):
    (tmp_path / "can0").mkdir()
    (tmp_path / "can0" / "operstate").write_text("down\n")
    with pytest.raises(CanPortError) as err:
        check_can_port("can1", tmp_path)
    msg = str(err.value)
    assert "'can1' does not exist (CAN ports here: ['can0'])" in msg
    assert "sudo ip link set can1 up type can bitrate 1000000" in msg and "can_activate.sh" in msg
    with pytest.raises(
        CanPortError, match="'can0' is 'down', not up; bring it up with: sudo ip link set can0 up"
    ):
        check_can_port("can0", tmp_path)
    with pytest.raises(CanPortError, match="'tvfdit_nocan' does not exist"):
        PiperArm("tvfdit_nocan", CONFIG.gripper["left_follower"]).connect()


class NeverEnables(PiperEmulator):
    def _handle(self, can_id, d, t):
        if can_id != 0x471:
            super()._handle(can_id, d, t)


def test_an_arm_that_does_not_enable_is_reported():
    channel = unique_channel("can_x")
    emu = NeverEnables(channel, start_mdeg=(0, 10000, -10000, 0, 0, 0))
    arm = PiperArm(channel, CONFIG.gripper["left_follower"], bustype="virtual", enable_timeout_s=0.3)
    try:
        arm.connect()
        np.testing.assert_allclose(arm.read().q[1], 10000 / MILLIDEG_PER_RAD, rtol=1e-6)
        with pytest.raises(ArmNotEnabledError, match=r"motors \[1, 2, 3, 4, 5, 6\] not enabled after 0.3 s"):
            arm.enable()
    finally:
        arm.close()
        emu.close()


def test_a_follower_that_loses_its_enable_is_reported(robot):
    robot.observe()
    robot.emulators["left_follower"].enabled[2] = False  # a driver fault in the firmware
    time.sleep(0.1)  # the six low-speed frames come round-robin at 200 Hz
    with pytest.raises(ArmNotEnabledError, match=r"motors \[3\] are no longer enabled"):
        robot.observe()


def test_estop_during_homing_ends_it_at_once():
    r = emulated_cobotmagic(CONFIG, home=False, rate_hz=RATE)  # from the Piper's zero pose, 0.3 rad from home
    try:
        with pytest.raises(ArmNotEnabledError, match="call reset"):
            r.act(HOME)  # not enabled and homed yet

        def estop_on_the_way() -> None:  # once joint 2 is a sixth of its way home, however slow the machine
            deadline = time.monotonic() + 10
            while emulator_q(r)[1] < 0.05 and time.monotonic() < deadline:
                time.sleep(0.002)
            r.estop()

        threading.Thread(target=estop_on_the_way, daemon=True).start()
        with pytest.raises(EStopActive, match="during homing"):
            r.reset()  # 0.5 rad/s: homing takes about 0.6 s
        q = emulator_q(r)[1]
        time.sleep(0.2)
        assert 0.05 <= q < 0.2 and abs(emulator_q(r)[1] - q) < 0.02  # stopped on the way, holding
    finally:
        r.close()


def test_the_rate_limit_counts_time_not_calls_on_the_bus():
    """The audit's case: ten act() calls in a tight loop commanded 0.6 rad in 0.08 s (7.5 rad/s against
    the Piper's 3). Read the joint-1 frames (0x155) the emulated firmware received."""
    r = emulated_cobotmagic(CONFIG, start=CONFIG.home, control_hz=25.0, rate_hz=RATE)
    emu = r.emulators["left_follower"]

    def joint1() -> list[float]:
        time.sleep(0.1)  # the frames in flight arrive
        return [c.values[0] / MILLIDEG_PER_RAD for c in list(emu.commands) if c.can_id == 0x155]

    try:
        assert r.description.max_delta[0] == pytest.approx(3.0 / 25)
        target = HOME.copy()
        target[0] = 2.0
        n = len(joint1())
        t0 = time.monotonic()
        for _ in range(10):
            r.act(target)
        elapsed = time.monotonic() - t0
        tight = joint1()[n:]
        assert len(tight) == 10
        # at most 3 rad/s over the loop's time, plus the first step's one period (1/25 s) since homing
        # (a bound per call moved 10 x 0.12 = 1.2 rad here, in far less time than 0.36 s)
        assert abs(tight[-1] - HOME[0]) <= 3.0 * (elapsed + 1 / 25) + 1e-3
        # at 50 Hz: one 3 rad/s step per call, never more than a 25 Hz tick's
        start = tight[-1]
        for _ in range(25):
            r.act(target)
            time.sleep(0.02)
        paced = joint1()[n + 10 :]
        steps = np.abs(np.diff([start, *paced]))
        assert len(paced) == 25 and steps.max() <= 3.0 / 25 + 1e-3
        assert paced[-1] - start > 0.5 * 3.0 * 25 * 0.02  # it does move at about the limit, not slower
    finally:
        r.close()
