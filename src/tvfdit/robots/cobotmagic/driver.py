"""The CobotMagic driver: :class:`PiperArm` over ``piper_sdk.C_PiperInterface_V2``, and
:class:`CobotMagic`, a :class:`~tvfdit.runtime.robot.Robot` over the two followers.

Every joint command goes through a :class:`~tvfdit.runtime.safety.SafetyLayer` built from the Piper
description (limits, 3 rad/s per joint) and then :func:`~tvfdit.robots.cobotmagic.piper.to_piper`
(limits again, finite or nothing): whatever :meth:`CobotMagic.act` is given, the frames on the bus
stay inside the Piper's limits and move a joint at most ``max_velocity`` times the time since the
previous command (never more than one control tick's ``max_delta``), however fast it is called.

Emergency stop (:meth:`CobotMagic.estop`). The SDK offers three ways to stop:

* ``EmergencyStop(0x01)`` (``MotionCtrl_1``, 0x150): the firmware's fast stop. The arm does not hold:
  per the SDK's demo notes it sinks slowly, and needs ``EmergencyStop(0x02)`` (reset) and enabling
  again before it moves;
* ``DisableArm(7)`` (0x471), or ``ResetPiper()``: the motors lose power and the arm falls;
* a joint command to the measured position: the motors stay on and hold it.

The default, ``estop = "hold"`` in ``robot.toml``, is the last: motion stops at once and the arms
hold where they are; :meth:`CobotMagic.act` then refuses every command until :meth:`CobotMagic.reset`.
``estop = "damped"`` sends the firmware's ``EmergencyStop(0x01)`` instead (for a fault where holding
is wrong, e.g. a collision), and ``reset()`` then resets and re-enables the arms. The SDK is imported
only in :meth:`PiperArm.connect`: this module loads without ``piper_sdk``.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from tvfdit.robots.cobotmagic.config import FOLLOWERS, LEADERS, CobotMagicConfig, GripperCalibration
from tvfdit.robots.cobotmagic.piper import from_piper, piper_description, to_piper
from tvfdit.runtime.safety import SafetyConfig, SafetyLayer

GRIPPER_EFFORT = 1000  # 0.001 N*m: 1 N*m, as the SDK's gripper demos use
_BRINGUP = (
    "bring it up with: sudo ip link set {port} up type can bitrate 1000000 (or the SDK's script: "
    "bash can_activate.sh {port} 1000000, shipped in the piper_sdk package)"
)


class CobotMagicError(RuntimeError):
    """A hardware problem a user can fix; the message names the arm and the fix."""


class CanPortError(CobotMagicError):
    """A CAN port is missing, down or at the wrong bitrate."""


class ArmNotEnabledError(CobotMagicError):
    """The arm did not report all motors enabled in time."""


class FeedbackTimeout(CobotMagicError):
    """The newest feedback of an arm is older than ``safety.feedback_timeout_s``."""


class EStopActive(CobotMagicError):
    """The emergency stop is latched: nothing is commanded until ``reset()``."""


class HomingError(CobotMagicError):
    """Homing did not reach the home pose in time."""


def check_can_port(port: str, sys_net: Path = Path("/sys/class/net")) -> None:
    """Raise :class:`CanPortError` unless the SocketCAN interface ``port`` exists and is up."""
    state_file = sys_net / port / "operstate"
    if not state_file.is_file():
        present = sorted(p.name for p in sys_net.iterdir() if "can" in p.name) if sys_net.is_dir() else []
        raise CanPortError(
            f"CAN port {port!r} does not exist (CAN ports here: {present or 'none'}). Plug in the arm's "
            f"USB-CAN adapter, then {_BRINGUP.format(port=port)}; or fix [can] in robot.toml"
        )
    state = state_file.read_text().strip()
    if state != "up":
        raise CanPortError(f"CAN port {port!r} is {state!r}, not up; {_BRINGUP.format(port=port)}")


@dataclasses.dataclass(frozen=True)
class ArmState:
    """One arm's reading: ``q`` (7,) float32 in policy units, ``stamp`` the bus time (``time.time``
    seconds) of the oldest of its joint and gripper frames (0.0: nothing received yet)."""

    q: np.ndarray
    stamp: float


class PiperArm:
    """One Piper on one CAN port. ``role``: ``"follower"`` (commanded, feedback from 0x2A5-0x2A8) or
    ``"leader"`` (a teaching arm: its joint commands, 0x155-0x159, are what it reads).
    ``bustype="virtual"`` is for the emulator (no port check)."""

    def __init__(
        self,
        port: str,
        calibration: GripperCalibration,
        role: str = "follower",
        *,
        bustype: str = "socketcan",
        speed_percent: int = 100,
        feedback_timeout_s: float = 0.1,
        enable_timeout_s: float = 3.0,
    ) -> None:
        if role not in ("follower", "leader"):
            raise ValueError(f"PiperArm role={role!r} must be 'follower' or 'leader'")
        self.port, self.calibration, self.role, self.bustype = port, calibration, role, bustype
        self.speed_percent, self.feedback_timeout_s = speed_percent, feedback_timeout_s
        self.enable_timeout_s = enable_timeout_s
        self.sdk: Any = None
        self.last_sent: tuple[list[int], int] | None = None  # (joints mdeg, gripper um) of the last command
        self._tx = threading.Lock()  # one command group at a time (the SDK shares one tx message)

    # ---- connection -----------------------------------------------------------------------

    def connect(self) -> PiperArm:
        """Open the port and start the SDK's reader thread; waits for the first feedback."""
        if self.bustype == "socketcan":
            check_can_port(self.port)
        try:
            from piper_sdk import C_PiperInterface_V2
        except ImportError as err:
            raise CobotMagicError("the CobotMagic needs piper_sdk: pip install 'tvfdit[cobotmagic]'") from err
        sdk = C_PiperInterface_V2(self.port, judge_flag=False, can_auto_init=False)
        try:
            sdk.CreateCanBus(self.port, bustype=self.bustype, expected_bitrate=1_000_000,
                             judge_flag=self.bustype == "socketcan")  # fmt: skip
        except ConnectionError as err:
            raise CanPortError(
                f"CAN port {self.port!r} could not be opened at 1000000 bit/s (see ip -details link show "
                f"{self.port}); {_BRINGUP.format(port=self.port)}"
            ) from err
        sdk.ConnectPort()
        self.sdk = sdk
        self.wait_feedback(max(self.enable_timeout_s, 1.0))
        return self

    def close(self) -> None:
        """Close the port. The SDK's threads are daemons it does not join: its reader waits in a
        ``recv()`` without timeout, its ``CanMonitor`` and rate counter have no public stop. They run
        Python and C only, so they end with the process without harm (docs/notes/cobotmagic-driver.md)."""
        if self.sdk is not None:
            self.sdk.DisconnectPort()
            self.sdk = None

    def _need(self) -> Any:
        if self.sdk is None:
            raise CobotMagicError(f"arm on {self.port!r} is not connected; call connect() first")
        return self.sdk

    # ---- reading --------------------------------------------------------------------------

    def read(self) -> ArmState:
        """The newest joints and gripper, in policy units, with their bus time."""
        sdk = self._need()
        if self.role == "follower":
            j, g = sdk.GetArmJointMsgs(), sdk.GetArmGripperMsgs()
            js, um = j.joint_state, g.gripper_state.grippers_angle
        else:
            j, g = sdk.GetArmJointCtrl(), sdk.GetArmGripperCtrl()
            js, um = j.joint_ctrl, g.gripper_ctrl.grippers_angle
        joints = (js.joint_1, js.joint_2, js.joint_3, js.joint_4, js.joint_5, js.joint_6)
        return ArmState(from_piper(joints, um, self.calibration), float(min(j.time_stamp, g.time_stamp)))

    def read_fresh(self, now: float | None = None) -> ArmState:
        """:meth:`read`, raising :class:`FeedbackTimeout` when it is older than the timeout."""
        state = self.read()
        age = (time.time() if now is None else now) - state.stamp
        limit = self.feedback_limit_s()
        if state.stamp == 0.0 or not age <= limit:
            what = "no feedback yet" if state.stamp == 0.0 else f"the newest feedback is {age:.3f} s old"
            hint = (" (a leader sends its joints only once set up as the teaching arm: the SDK's "
                    "demo piper_set_master.py)" if self.role == "leader" else "")  # fmt: skip
            allowed = f", allowed here {limit:.3f} s" if limit > self.feedback_timeout_s else ""
            raise FeedbackTimeout(
                f"{self.role} arm on {self.port!r}: {what} (> safety.feedback_timeout_s = "
                f"{self.feedback_timeout_s} s{allowed}); check its power and CAN cable (candump {self.port}){hint}"
            )
        return state

    def feedback_limit_s(self) -> float:
        """The oldest feedback :meth:`read_fresh` accepts (s): ``feedback_timeout_s`` (an emulated
        arm adds the time its emulated firmware was starved)."""
        return self.feedback_timeout_s

    def wait_feedback(self, timeout_s: float) -> ArmState:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                return self.read_fresh()
            except FeedbackTimeout:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.01)

    def enabled(self) -> list[bool]:
        return list(self._need().GetArmEnableStatus())

    # ---- commanding -----------------------------------------------------------------------

    def enable(self) -> None:
        """Enable the six motors and the gripper (at its measured stroke), then CAN joint control
        (MotionCtrl_2: CAN mode, MOVE J, speed percent); :class:`ArmNotEnabledError` on timeout."""
        sdk = self._need()
        deadline = time.monotonic() + self.enable_timeout_s
        while not all(sdk.GetArmEnableStatus()):
            if time.monotonic() > deadline:
                off = [i + 1 for i, on in enumerate(sdk.GetArmEnableStatus()) if not on]
                status = sdk.GetArmStatus().arm_status
                raise ArmNotEnabledError(
                    f"arm on {self.port!r}: motors {off} not enabled after {self.enable_timeout_s} s (arm "
                    f"status {status.arm_status:#04x}); check the arm's power and its e-stop button, or raise "
                    "safety.enable_timeout_s"
                )
            with self._tx:
                sdk.EnableArm(7)
            time.sleep(0.02)
        # the gripper's target: the last one sent (no jump), else its measured stroke
        um = self.last_sent[1] if self.last_sent else sdk.GetArmGripperMsgs().gripper_state.grippers_angle
        with self._tx:
            sdk.GripperCtrl(int(um), GRIPPER_EFFORT, 0x01, 0)
            sdk.MotionCtrl_2(0x01, 0x01, self.speed_percent, 0x00)

    def disable(self) -> None:
        sdk = self._need()
        with self._tx:
            sdk.DisableArm(7)
            sdk.GripperCtrl(0, 0, 0x00, 0)

    def command(self, q: np.ndarray) -> None:
        """Send one arm's (7,) policy command (clipped to the limits; ValueError if not finite)."""
        sdk = self._need()
        joints, um = to_piper(q, self.calibration)
        with self._tx:
            sdk.MotionCtrl_2(0x01, 0x01, self.speed_percent, 0x00)
            sdk.JointCtrl(*joints)
            sdk.GripperCtrl(um, GRIPPER_EFFORT, 0x01, 0)
            self.last_sent = (joints, um)

    def emergency_stop(self) -> None:
        with self._tx:
            self._need().EmergencyStop(0x01)

    def resume(self) -> None:
        """Leave the firmware's emergency stop (``EmergencyStop(0x02)``: the motors lose power)."""
        with self._tx:
            self._need().EmergencyStop(0x02)


class Cameras(Protocol):
    """What :class:`CobotMagic` needs of a camera set (``tvfdit.robots.cameras.CameraSet``):
    ``names`` (the policy's cameras), ``image_size`` (H, W), ``read() -> {name: frame}`` where a
    frame has ``image`` uint8 (H, W, 3), and ``close()``."""

    names: tuple[str, ...]
    image_size: tuple[int, int]

    def read(self) -> Mapping[str, Any]: ...

    def close(self) -> None: ...


class CobotMagic:
    """The CobotMagic as a :class:`~tvfdit.runtime.robot.Robot`: 14 joints (left follower first).

    ``arms`` maps the four names of :data:`~tvfdit.robots.cobotmagic.config.ARMS` (the leaders may be
    missing: no recording then) to connected :class:`PiperArm` s. Build it with :meth:`connect`
    (the robot) or :func:`~tvfdit.robots.cobotmagic.emulator.emulated_cobotmagic` (emulated arms).
    """

    def __init__(self, config: CobotMagicConfig, arms: Mapping[str, PiperArm], cameras: Cameras | None = None,
                 control_hz: float = 50.0) -> None:  # fmt: skip
        missing = [a for a in FOLLOWERS if a not in arms]
        if missing:
            raise ValueError(f"CobotMagic needs the follower arms, missing {missing}")
        self.config, self.arms, self.cameras = config, dict(arms), cameras
        names = tuple(cameras.names) if cameras is not None else ()
        size = tuple(cameras.image_size) if cameras is not None else (224, 224)
        self.description = piper_description(config.home, names, size, control_hz)
        watchdog = SafetyConfig(observation_timeout_s=config.feedback_timeout_s, action_timeout_s=1e9,
                                startup_timeout_s=1e9)  # fmt: skip
        self.safety = SafetyLayer(self.description, watchdog)
        self._safety_config = watchdog
        self._estopped = False
        self._tick = 0
        self._last_sent: np.ndarray | None = None  # (14,) the last command sent, in policy units
        self._t_last_sent = 0.0  # when (time.monotonic)
        self._running = False  # enabled and homed by reset()
        self._lock = threading.Lock()  # act / estop: one command at a time

    @classmethod
    def connect(
        cls,
        config: CobotMagicConfig,
        cameras: Cameras | None = None,
        leaders: bool = True,
        home: bool = True,
        control_hz: float = 50.0,
    ) -> CobotMagic:
        """Open the CAN ports of the followers (and the leaders); with ``home``, :meth:`reset`: enable
        and home the followers."""
        names = FOLLOWERS + (LEADERS if leaders else ())
        arms: dict[str, PiperArm] = {}
        try:
            for name in names:
                arm = PiperArm(config.can[name], config.gripper[name], "leader" if name in LEADERS else "follower",
                               speed_percent=config.speed_percent, feedback_timeout_s=config.feedback_timeout_s,
                               enable_timeout_s=config.enable_timeout_s)  # fmt: skip
                arms[name] = arm.connect()
        except BaseException:
            for arm in arms.values():
                arm.close()
            raise
        robot = cls(config, arms, cameras, control_hz)
        return robot.homed() if home else robot

    def homed(self) -> CobotMagic:
        """Enable and home the followers (:meth:`reset`); on any failure close every arm first."""
        try:
            self.reset()
        except BaseException:
            self.close()
            raise
        return self

    @classmethod
    def emulated(
        cls, config: CobotMagicConfig | None = None, cameras: Cameras | None = None, **kw: Any
    ) -> CobotMagic:
        """Four emulated arms (see :func:`~tvfdit.robots.cobotmagic.emulator.emulated_cobotmagic`)."""
        from tvfdit.robots.cobotmagic.emulator import emulated_cobotmagic

        return emulated_cobotmagic(config, cameras, **kw)

    @property
    def followers(self) -> tuple[PiperArm, PiperArm]:
        return self.arms["left_follower"], self.arms["right_follower"]

    @property
    def estopped(self) -> bool:
        return self._estopped

    # ---- reading --------------------------------------------------------------------------

    def follower_state(self) -> tuple[np.ndarray, float]:
        """(14,) measured positions and the oldest feedback time; raises :class:`FeedbackTimeout`."""
        now = time.time()
        left, right = (arm.read_fresh(now) for arm in self.followers)
        return np.concatenate([left.q, right.q]), min(left.stamp, right.stamp)

    def observe(self) -> dict[str, Any]:
        """``{"images", "qpos" (14,), "t_feedback"}``; raises :class:`FeedbackTimeout` when an arm's
        feedback stopped, :class:`ArmNotEnabledError` when a follower's motor lost its enable (the
        control loop counts either and its watchdog holds)."""
        qpos, stamp = self.follower_state()
        if self._running:
            for arm in self.followers:
                off = [i + 1 for i, on in enumerate(arm.enabled()) if not on]
                if off:
                    raise ArmNotEnabledError(
                        f"follower arm on {arm.port!r}: motors {off} are no longer enabled (a fault, or its "
                        "e-stop button); the commands do nothing until it is reset"
                    )
        images = {} if self.cameras is None else {n: f.image for n, f in self.cameras.read().items()}
        return {"images": images, "qpos": qpos, "t_feedback": stamp}

    def leader_action(self) -> np.ndarray:
        """(14,) the two leaders' joint commands in policy units (what a recording stores as the action)."""
        missing = [a for a in LEADERS if a not in self.arms]
        if missing:
            raise CobotMagicError(
                f"no leader arms connected ({missing}): connect with leaders=True to record"
            )
        now = time.time()
        left, right = (self.arms[a].read_fresh(now) for a in LEADERS)
        return np.concatenate([left.q, right.q])

    # ---- commanding -----------------------------------------------------------------------

    def _send(self, target: np.ndarray | None) -> np.ndarray | None:
        """``target`` (or a hold, when None) through the safety layer to both followers; the command
        sent, or None when the position is unknown. Called with ``self._lock`` held."""
        try:
            qpos, stamp = self.follower_state()
            age = time.time() - stamp
        except FeedbackTimeout:
            qpos, age = None, float("inf")  # the safety layer's watchdog holds the previous command
        safe = self.safety.step(self._tick, target, qpos, observation_age_s=age)
        self._tick += 1
        if safe.command is not None:
            self._command(safe.command)
        return safe.command

    def _command(self, command: np.ndarray) -> None:
        for arm, q in zip(self.followers, (command[:7], command[7:])):
            arm.command(q)
        self._last_sent, self._t_last_sent = command.copy(), time.monotonic()

    def _layer(self, description: Any) -> SafetyLayer:
        """A safety layer whose first rate limit is against the last command sent, so the commands
        stay rate-continuous across homing, e-stop and reset, if the arms are within one tick's
        ``max_delta`` of it; otherwise (an arm that sank after a "damped" e-stop) against a freshly
        proven measurement, as a fresh layer does. Its speed limit counts from when that command was
        sent (time.monotonic, the layer's clock)."""
        layer = SafetyLayer(description, self._safety_config)
        if self._last_sent is not None:
            try:
                qpos, _ = self.follower_state()
            except FeedbackTimeout:
                return layer
            if np.all(np.abs(qpos - self._last_sent) <= np.asarray(self.description.max_delta)):
                layer.resume_from(self._last_sent, self._t_last_sent)
        return layer

    def act(self, action: np.ndarray) -> None:
        """Command both followers (clamped and rate-limited); :class:`EStopActive` after :meth:`estop`."""
        with self._lock:
            if self._estopped:
                raise EStopActive("emergency stop is latched: the arms hold; call reset() to go on")
            if not self._running:
                raise ArmNotEnabledError("the followers are not enabled and homed yet: call reset() first")
            self._send(action)

    def teleop_step(self) -> np.ndarray:
        """Read the leaders, command the followers to follow them (through the limits), return the
        leaders' action (14,)."""
        action = self.leader_action()
        self.act(action)
        return action

    def estop(self) -> None:
        """Stop at once and latch (module docstring): "hold" commands the measured position, "damped"
        sends the firmware's emergency stop. Safe from any thread; not from a signal handler (it takes
        the SDK's locks): a handler should hand it to a thread."""
        self._estopped = True  # act() refuses from now on, even before the lock is ours
        with self._lock:
            if self.config.estop == "damped":
                for arm in self.followers:
                    arm.emergency_stop()
                return
            try:
                qpos, _ = self.follower_state()
            except FeedbackTimeout:
                qpos = None  # no fresh measurement: hold the last command (the firmware's target)
            self._send(qpos)

    def stop(self) -> None:
        """The loop ended: hold the measured position (nothing more will be commanded)."""
        if self._estopped and self.config.estop == "damped":
            return
        with self._lock:
            try:
                qpos, _ = self.follower_state()
            except FeedbackTimeout:
                return  # the firmware keeps its last target
            self._send(qpos)

    def reset(self, seed: int | None = None) -> None:
        """Clear the e-stop, enable the followers and home them at ``home.max_speed``."""
        with self._lock:
            self._running = False
            if self._estopped and self.config.estop == "damped":
                for arm in self.followers:
                    arm.resume()
                time.sleep(0.05)
            self._estopped = False  # an estop() from here on ends the homing
            for arm in self.followers:
                arm.enable()
            self._home()
            self.safety = self._layer(self.description)
            self._running = True

    def _home(self) -> None:
        """Ramp from the measured position to ``config.home`` at the homing speed, at 50 Hz; an
        :meth:`estop` ends it within a tick (:class:`EStopActive`)."""
        c, hz = self.config, self.description.control_hz
        speeds = (c.homing_speed,) * 6 + (1.0,)
        slow = self._layer(dataclasses.replace(self.description, max_velocity=speeds * 2))
        target = np.asarray(c.home, dtype=np.float32)
        deadline = time.monotonic() + c.homing_timeout_s
        tick, next_t = 0, time.monotonic()
        while True:
            if self._estopped:  # estop() waits for the lock: end the homing at once
                raise EStopActive("emergency stop during homing: the arms hold; call reset() to go on")
            qpos, stamp = self.follower_state()
            cmd = slow.step(tick, target, qpos, observation_age_s=time.time() - stamp).command
            if cmd is not None:
                self._command(cmd)
            joints = np.r_[0:6, 7:13]
            if (
                cmd is not None
                and np.array_equal(cmd, target)
                and np.all(np.abs(qpos - target)[joints] < 0.02)
            ):
                return
            if time.monotonic() > deadline:
                raise HomingError(
                    f"the followers did not reach home.pose within home.timeout_s = {c.homing_timeout_s} s "
                    f"(largest joint error {np.abs(qpos - target)[joints].max():.3f} rad); raise the timeout "
                    "or home.max_speed, or check the arms"
                )
            tick += 1
            next_t += 1.0 / hz
            time.sleep(max(next_t - time.monotonic(), 0.0))

    def close(self) -> None:
        """Disconnect every arm (the followers keep their last target; disable them first to release)."""
        for arm in self.arms.values():
            arm.close()
        if self.cameras is not None:
            self.cameras.close()
