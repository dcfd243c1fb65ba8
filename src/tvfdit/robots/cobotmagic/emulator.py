"""An emulated Piper firmware on python-can's in-process ``virtual`` bus, for tests and the bench.

**What is real.** The SDK: ``piper_sdk.C_PiperInterface_V2`` with its CAN wrapper (``C_STD_CAN``), its
protocol encoder and decoder (``C_PiperParserV2``), its reader thread and its state. Nothing of it is
mocked or patched. The SDK reaches the virtual bus through its own public seam,
``CreateCanBus(can_name, bustype="virtual", judge_flag=False)``, which builds
``can.interface.Bus(channel=can_name, bustype="virtual")``; that is the only difference from the
robot, where :class:`~tvfdit.robots.cobotmagic.driver.PiperArm` passes ``bustype="socketcan"`` and
checks the port first. The frames on the bus are the Piper's: the same ids, bytes and byte order.

**What is emulated** (:class:`PiperEmulator`, one per arm, its own thread at ``rate_hz``, 200 Hz):
the firmware behind a port. This module encodes and decodes the frames itself (``struct``, big
endian, from the protocol tables in the SDK's ``piper_msgs/msg_v2``), so the SDK's codec is checked
against an independent one. A *follower* decodes

* 0x471 motor enable / disable (motor 7 or 0xFF: all six), 0x159 gripper control (target stroke,
  enable codes 0x00-0x03), 0x151 MotionCtrl_2 (control mode, MOVE mode, speed percent),
* 0x155-0x157 joint targets (0.001 degree), 0x150 MotionCtrl_1 emergency stop (0x01) and reset (0x02),

and answers, every cycle, with 0x2A1 arm status, 0x2A5-0x2A7 joint feedback, 0x2A8 gripper
feedback, and one of the six 0x261-0x266 low-speed driver frames (which carry the enable bits).
The joints follow their target with first-order dynamics (time constant ``tau_s``) capped at
3 rad/s x speed percent, only while enabled, in CAN control mode (0x01) and not e-stopped. A
*leader* ignores commands and sends 0x155-0x157 and 0x159 from a scripted trajectory, as a Piper
set up as a teaching (master) arm does.

**Not emulated**: gravity, contact, collision protection, end-pose frames (0x2A2-0x2A4), the
high-speed driver frames (0x251-0x256), the leaders' offset feedback (0x2B1...), parameter queries
(0x472, 0x4AF: ignored), MIT mode, and the real e-stop's slow sinking (here the joints freeze).

The SDK opens two virtual buses on Linux (a receiving and a sending one); on a virtual channel the
sending one also gets every frame, which on SocketCAN the kernel would not deliver to it. Nobody
reads it, so :meth:`PiperEmulator.drain` empties it every cycle (through python-can's ``recv``).

**The watchdog.** The firmware runs as threads of the control process, so a busy host can starve
them, which a Piper's own controller never is. An emulated arm (:class:`EmulatedPiperArm`) keeps
the robot's ``feedback_timeout_s`` and adds only the time its firmware thread was measured to be
behind its own schedule (:meth:`PiperEmulator.stall_s`); the SDK's delays count in full, as on the
robot, and feedback that stops (``feedback_paused``, dropped frames) trips it as on the robot.

**Why threads, not processes.** python-can offers no bus between processes that stays on the
loopback here: ``udp_multicast`` binds every interface and sends through the default multicast
route (off the host, TTL 1); ``socketcan`` needs a ``vcan`` interface, which only root can create;
``slcan`` over ``socket://127.0.0.1`` needs pyserial and reads a byte per call; ``socketcand``
needs a host argument that the SDK's ``CreateCanBus`` does not pass. The SDK's public seam takes a
channel and a bus type only. So the firmware stays in-process, and its cost is kept low: the log of
received commands is named tuples, ``tvfdit run`` emulates the followers only, and
:mod:`tvfdit.robots.recorder` and ``tvfdit run`` freeze the heap before their loops (a full
collector pass is longer than the watchdog on a loaded machine).
"""

from __future__ import annotations

import itertools
import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from tvfdit.robots.cobotmagic.config import ARMS, EXAMPLE, LEADERS, CobotMagicConfig, load_config
from tvfdit.robots.cobotmagic.driver import Cameras, CobotMagic, PiperArm
from tvfdit.robots.cobotmagic.piper import JOINT_HIGH, JOINT_LOW, JOINT_MAX_SPEED, MILLIDEG_PER_RAD, to_piper

_channel_ids = itertools.count()


def unique_channel(port: str) -> str:
    """A virtual channel name no other emulated arm in this process uses (the SDK keeps one
    interface per name for the life of the process)."""
    return f"{port}@emulated{next(_channel_ids)}"


class CommandFrame(NamedTuple):
    """A command frame the emulator received: bus time, id and the decoded values (one object per
    frame, no ``__dict__``: half the objects a dataclass adds to the collector's passes)."""

    t: float
    can_id: int
    values: tuple[int, ...]


LeaderTrajectory = Callable[[float], tuple[list[int], int]]  # t (s) -> (6 joints mdeg, gripper um)


class PiperEmulator:
    """One emulated Piper on virtual channel ``channel`` (see the module docstring).

    Faults for tests: :attr:`feedback_paused` (a set Event stops all feedback), ``drop_prob`` (each
    feedback frame is dropped with this probability) and ``jitter_s`` (each cycle is delayed by up to
    this much more), drawn from ``seed``.
    """

    def __init__(
        self,
        channel: str,
        role: str = "follower",
        *,
        start_mdeg: tuple[int, ...] = (0,) * 6,
        start_gripper_um: int = 0,
        trajectory: LeaderTrajectory | None = None,
        rate_hz: float = 200.0,
        tau_s: float = 0.03,
        drop_prob: float = 0.0,
        jitter_s: float = 0.0,
        seed: int = 0,
        keep_commands: int = 200_000,
    ) -> None:
        import can

        if role not in ("follower", "leader"):
            raise ValueError(f"PiperEmulator role={role!r} must be 'follower' or 'leader'")
        if role == "leader" and trajectory is None:
            raise ValueError("an emulated leader needs a trajectory: t -> (6 joints in mdeg, gripper um)")
        self.channel, self.role, self.trajectory = channel, role, trajectory
        self.rate_hz, self.tau_s, self.drop_prob, self.jitter_s = rate_hz, tau_s, drop_prob, jitter_s
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self._rng = np.random.default_rng(seed)
        self.feedback_paused = threading.Event()
        self.commands: deque[CommandFrame] = deque(maxlen=keep_commands)
        self.unknown_ids: set[int] = set()
        # firmware state
        self.q = np.asarray(start_mdeg, dtype=np.float64)  # mdeg
        self.target = self.q.copy()
        self.gripper = float(start_gripper_um)
        self.gripper_target = self.gripper
        self.enabled = [False] * 6
        self.gripper_enabled = False
        self.ctrl_mode, self.move_mode, self.speed_percent = 0x00, 0x01, 0
        self.estopped = False
        self._low_spd_motor = 0
        self._drain: list[object] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"piper-emulator-{channel}", daemon=True)
        self._t0 = self._wake = time.perf_counter()  # _wake: when the thread means to run next
        self._late: deque[float] = deque(maxlen=max(int(rate_hz / 4), 1))  # its last cycles' lateness
        self._thread.start()

    # ---- life -----------------------------------------------------------------------------

    def drain(self, bus: object) -> None:
        """Also empty ``bus`` (python-can) every cycle: the SDK's sending bus (module docstring)."""
        self._drain.append(bus)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.bus.shutdown()

    @property
    def moving(self) -> bool:
        return self.role == "follower" and self.ctrl_mode == 0x01 and all(self.enabled) and not self.estopped

    def joints_rad(self) -> np.ndarray:
        return self.q / MILLIDEG_PER_RAD

    # ---- the firmware loop ----------------------------------------------------------------

    def stall_s(self) -> float:
        """How far this firmware's thread fell behind its own schedule in the last quarter second, or
        is behind now (s): the time its frames were late because the host starved the thread, which
        a Piper's own controller never is (its newest frame is never more than a cycle old).
        Injected delays (``jitter_s``) do not count, nor does a firmware that was stopped or failed
        (0.0: it sends nothing, as a Piper that is off)."""
        if self._stop.is_set() or not self._thread.is_alive():
            return 0.0
        behind = time.perf_counter() - self._wake  # > 0: it should be running and is not
        return max(behind, max(list(self._late), default=0.0), 0.0)

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        k, last = 0, time.perf_counter()
        while not self._stop.is_set():
            now = time.perf_counter()
            self._late.append(now - self._wake)  # woken this long after it meant to
            self._wake = now
            self._receive()
            self._empty_drained()
            self._step(min(now - last, 0.1))
            last = now
            if self.role == "leader":
                self._send_leader(now - self._t0)
            elif not self.feedback_paused.is_set():
                self._send_feedback()
            k += 1
            delay = self._t0 + k * period - time.perf_counter()
            if self.jitter_s > 0:
                delay += float(self._rng.uniform(0.0, self.jitter_s))
            if delay > 0:
                self._wake = time.perf_counter() + delay
                self._stop.wait(delay)
            elif delay < -period:  # fell behind: skip, do not burst
                k = int((time.perf_counter() - self._t0) / period)

    def _empty_drained(self) -> None:
        import can

        for bus in list(self._drain):
            try:
                while bus.recv(timeout=0) is not None:  # type: ignore[attr-defined]
                    pass
            except can.CanOperationError:  # the SDK closed it (DisconnectPort)
                self._drain.remove(bus)

    def _receive(self) -> None:
        while (msg := self.bus.recv(timeout=0)) is not None:
            self._handle(msg.arbitration_id, bytes(msg.data), msg.timestamp)

    def _handle(self, can_id: int, d: bytes, t: float) -> None:
        if self.role == "leader":
            return  # a teaching arm takes no commands
        if can_id in (0x155, 0x156, 0x157):
            a, b = struct.unpack(">ii", d[:8])
            self.commands.append(CommandFrame(t, can_id, (a, b)))
            i = 2 * (can_id - 0x155)
            self.target[i], self.target[i + 1] = a, b
        elif can_id == 0x159:
            angle, effort, code, zero = struct.unpack(">iHBB", d[:8])
            self.commands.append(CommandFrame(t, can_id, (angle, effort, code, zero)))
            self.gripper_enabled = code in (0x01, 0x03)
            if self.gripper_enabled:
                self.gripper_target = float(angle)
        elif can_id == 0x151:
            self.ctrl_mode, self.move_mode, self.speed_percent = d[0], d[1], d[2]
            self.commands.append(CommandFrame(t, can_id, (d[0], d[1], d[2], d[3])))
        elif can_id == 0x471:
            motor, flag = d[0], d[1]
            self.commands.append(CommandFrame(t, can_id, (motor, flag)))
            which = range(6) if motor in (7, 0xFF) else [motor - 1] if 1 <= motor <= 6 else []
            for j in which:
                self.enabled[j] = flag == 0x02
            if motor in (7, 0xFF) and flag == 0x01:
                self.gripper_enabled = False
        elif can_id == 0x150:
            self.commands.append(CommandFrame(t, can_id, (d[0], d[1], d[2])))
            if d[0] == 0x01:  # fast emergency stop
                self.estopped = True
            elif d[0] == 0x02:  # resume / reset: clears the stop, the motors lose power
                self.estopped, self.enabled, self.ctrl_mode = False, [False] * 6, 0x00
                self.target = self.q.copy()
        else:
            self.unknown_ids.add(can_id)

    def _step(self, dt: float) -> None:
        if self.moving:
            alpha = 1.0 - np.exp(-dt / self.tau_s)
            cap = JOINT_MAX_SPEED * MILLIDEG_PER_RAD * self.speed_percent / 100.0 * dt
            self.q += np.clip(alpha * (self.target - self.q), -cap, cap)
        else:
            self.target = self.q.copy()  # a disabled or stopped arm does not catch up later
        if self.gripper_enabled and not self.estopped:
            self.gripper += (1.0 - np.exp(-dt / self.tau_s)) * (self.gripper_target - self.gripper)

    # ---- frames out -----------------------------------------------------------------------

    def _send(self, can_id: int, data: bytes) -> None:
        import can

        if self.drop_prob > 0 and self._rng.random() < self.drop_prob:
            return
        self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))

    def _send_feedback(self) -> None:
        q = [round(v) for v in self.q]
        reached = bool(np.all(np.abs(self.target - self.q) < 100))
        arm_status = 0x01 if self.estopped else 0x00
        self._send(
            0x2A1,
            struct.pack(">BBBBBBH", self.ctrl_mode, arm_status, self.move_mode, 0, int(not reached), 0, 0),
        )
        self._send(0x2A5, struct.pack(">ii", q[0], q[1]))
        self._send(0x2A6, struct.pack(">ii", q[2], q[3]))
        self._send(0x2A7, struct.pack(">ii", q[4], q[5]))
        gripper_status = 0x40 if self.gripper_enabled else 0x00  # bit 6: driver enabled
        self._send(0x2A8, struct.pack(">ihBB", round(self.gripper), 0, gripper_status, 0))
        j = self._low_spd_motor
        foc = 0x40 if self.enabled[j] else 0x00
        # voltage 0.1 V, driver temperature, motor temperature, status bits, bus current 0.001 A
        self._send(0x261 + j, struct.pack(">HhbBH", 240, 30, 30, foc, 0))
        self._low_spd_motor = (j + 1) % 6

    def _send_leader(self, t: float) -> None:
        assert self.trajectory is not None
        joints, gripper_um = self.trajectory(t)
        self.q = np.asarray(joints, dtype=np.float64)
        self.gripper = float(gripper_um)
        self._send(0x155, struct.pack(">ii", joints[0], joints[1]))
        self._send(0x156, struct.pack(">ii", joints[2], joints[3]))
        self._send(0x157, struct.pack(">ii", joints[4], joints[5]))
        self._send(0x159, struct.pack(">iHBB", gripper_um, 1000, 0x01, 0x00))


# ---- a whole emulated CobotMagic ---------------------------------------------------------------


def _sine_leader(offset: float) -> Callable[[float], np.ndarray]:
    """A slow scripted leader: each joint a small sine around the middle of its range (policy units)."""
    mid = (np.asarray(JOINT_LOW) + np.asarray(JOINT_HIGH)) / 2
    phases = np.arange(6) * 0.7 + offset

    def trajectory(t: float) -> np.ndarray:
        q = np.empty(7)
        q[:6] = mid + 0.2 * np.sin(2 * np.pi * 0.25 * t + phases)
        q[6] = 0.5 + 0.4 * np.sin(2 * np.pi * 0.2 * t + offset)
        return q

    return trajectory


@dataclass(frozen=True)
class SyntheticFrame:
    image: np.ndarray
    t_capture: float
    seq: int


class SyntheticCameras:
    """Stand-in cameras for the emulated robot: each ``read()`` gives every camera a new frame whose
    pixels show the frame number (a moving bar). Not the camera layer (``tvfdit.robots.cameras``)."""

    def __init__(self, names: tuple[str, ...] = ("top", "left_wrist", "right_wrist"),
                 image_size: tuple[int, int] = (224, 224)) -> None:  # fmt: skip
        self.names, self.image_size, self.seq = tuple(names), tuple(image_size), 0

    def read(self) -> dict[str, SyntheticFrame]:
        h, w = self.image_size
        self.seq += 1
        out = {}
        for i, name in enumerate(self.names):
            img = np.full((h, w, 3), 40 + 30 * i, dtype=np.uint8)
            x = (3 * self.seq) % w
            img[:, x : x + max(w // 16, 1)] = 220
            out[name] = SyntheticFrame(img, time.perf_counter(), self.seq)
        return out

    def close(self) -> None:
        """Nothing to release."""


def emulated_cobotmagic(
    config: CobotMagicConfig | None = None,
    cameras: Cameras | None = None,
    *,
    leader_trajectories: dict[str, Callable[[float], np.ndarray]] | None = None,
    start: tuple[float, ...] | None = None,
    home: bool = True,
    leaders: bool = True,
    control_hz: float = 50.0,
    rate_hz: float = 200.0,
    drop_prob: float = 0.0,
    jitter_s: float = 0.0,
    seed: int = 0,
) -> EmulatedCobotMagic:
    """A :class:`~tvfdit.robots.cobotmagic.driver.CobotMagic` over four emulated Pipers.

    ``config``: a :class:`CobotMagicConfig` (default: the shipped ``robot.example.toml``).
    ``leader_trajectories``: ``{"left_leader": f, "right_leader": g}``, each ``t (s) -> (7,)`` in
    policy units (default: slow sines). ``start`` (14,): the followers' start pose (default: the
    Piper's zero pose). ``home``: enable and home the followers (``reset()``), as
    ``CobotMagic.connect`` does. ``leaders``: also emulate the two leaders (False: the followers only,
    as ``tvfdit run`` connects the robot, and half the threads). ``control_hz``: the rate ``act()``
    is called at (the safety layer's ``max_delta`` is per call). ``rate_hz``: the emulated firmware's cycle. The emulators are at ``robot.emulators[arm]``; ``robot.close()``
    stops them.
    """

    cfg = load_config(EXAMPLE) if config is None else config
    trajectories = {"left_leader": _sine_leader(0.0), "right_leader": _sine_leader(1.5)}
    trajectories.update(leader_trajectories or {})
    start_q = np.zeros(14) if start is None else np.asarray(start, dtype=np.float64)
    emulators: dict[str, PiperEmulator] = {}
    arms: dict[str, PiperArm] = {}
    try:
        for i, name in enumerate(ARMS):
            if name in LEADERS and not leaders:
                continue
            channel = unique_channel(cfg.can[name])
            cal = cfg.gripper[name]
            if name in LEADERS:
                f = trajectories[name]

                def trajectory(t: float, f=f, cal=cal) -> tuple[list[int], int]:
                    return to_piper(f(t), cal)

                emu = PiperEmulator(channel, "leader", trajectory=trajectory, rate_hz=rate_hz, seed=seed + i)
            else:
                side = 0 if name == "left_follower" else 7
                joints, um = to_piper(start_q[side : side + 7], cal)
                emu = PiperEmulator(channel, "follower", start_mdeg=tuple(joints), start_gripper_um=um,
                                    rate_hz=rate_hz, drop_prob=drop_prob, jitter_s=jitter_s, seed=seed + i)  # fmt: skip
            emulators[name] = emu
            role = "leader" if name in LEADERS else "follower"
            arm = EmulatedPiperArm(emu, channel, cal, role, speed_percent=cfg.speed_percent,
                                   feedback_timeout_s=cfg.feedback_timeout_s, enable_timeout_s=cfg.enable_timeout_s)  # fmt: skip
            arms[name] = arm.connect()
            emu.drain(arm.sdk.GetCanBus().send_bus)
    except BaseException:
        for arm in arms.values():
            arm.close()
        for emu in emulators.values():
            emu.close()
        raise
    robot = EmulatedCobotMagic(cfg, arms, cameras, control_hz)
    robot.emulators = emulators
    return robot.homed() if home else robot


class EmulatedPiperArm(PiperArm):
    """A :class:`PiperArm` on the virtual bus of ``emulator``. Its watchdog is the robot's,
    ``feedback_timeout_s``, plus the time the emulated firmware's thread was starved by the host
    (:meth:`PiperEmulator.stall_s`): a Piper's controller is never starved by the PC, so on the robot
    only the SDK's side of that delay could occur. The SDK's own delays count in full, as on the robot."""

    def __init__(self, emulator: PiperEmulator, *args: Any, **kw: Any) -> None:
        super().__init__(*args, bustype="virtual", **kw)
        self.emulator = emulator

    def feedback_limit_s(self) -> float:
        return self.feedback_timeout_s + self.emulator.stall_s()


class EmulatedCobotMagic(CobotMagic):
    """A CobotMagic over emulated arms: :attr:`emulators` maps each arm's name to its
    :class:`PiperEmulator`; ``close()`` also stops them."""

    emulators: dict[str, PiperEmulator]

    def close(self) -> None:
        try:
            super().close()
        finally:
            for emu in self.emulators.values():
                emu.close()
