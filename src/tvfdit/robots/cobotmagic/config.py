"""``robot.toml``: the CobotMagic's CAN ports, home pose, gripper calibration and watchdog (no SDK needed).

The file has five tables (the shipped ``robot.example.toml`` shows every key)::

    [can]       left_follower, right_follower, left_leader, right_leader   (port names, e.g. "can_left")
    [home]      pose = [14 values]: per arm 6 joints in rad then the gripper in 0..1 (left arm first);
                max_speed (rad/s, the homing speed bound), timeout_s (<= 3600 s)
    [gripper.<arm>]   open_um, closed_um: the gripper's stroke fully open and closed, in micrometres as
                the SDK reports it (GetArmGripperMsgs().gripper_state.grippers_angle), per arm
                (<arm> is left_follower, right_follower, left_leader or right_leader); every arm's
                table is required: there is no default calibration
    [safety]    feedback_timeout_s (<= 1 s), enable_timeout_s (<= 60 s), estop ("hold" or "damped"),
                speed_percent (an integer in 1..100)
    [cameras.<name>]  passed through untouched to the camera layer (``CameraSet.from_config``)

Every bad value raises :class:`~tvfdit.config.ConfigError` naming the key and the fix; a bool is
never taken for an integer (``speed_percent = true`` is refused, not 1 %), and a timeout must be a
finite number of seconds within its bound.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import tomllib

from tvfdit.config import ConfigError, did_you_mean

ARMS = ("left_follower", "right_follower", "left_leader", "right_leader")
FOLLOWERS = ("left_follower", "right_follower")
LEADERS = ("left_leader", "right_leader")
EXAMPLE = Path(__file__).with_name("robot.example.toml")

_TABLES = ("can", "home", "gripper", "safety", "cameras")
_HOME_KEYS = ("pose", "max_speed", "timeout_s")
_SAFETY_KEYS = ("feedback_timeout_s", "enable_timeout_s", "estop", "speed_percent")
_GRIPPER_KEYS = ("open_um", "closed_um")
# The Piper's gripper stroke is 0..70 mm (piper_sdk piper_param/piper_param_manager.py, "gripper_range").
GRIPPER_MAX_UM = 70_000
HOMING_TIMEOUT_MAX_S = 3600.0  # homing at the slowest useful speed still ends within minutes
ENABLE_TIMEOUT_MAX_S = 60.0  # the Piper reports its motors enabled within a second or two


@dataclass(frozen=True)
class GripperCalibration:
    """The stroke reading (micrometres) of one gripper fully open and fully closed: normalised 1 and 0."""

    open_um: int
    closed_um: int

    def __post_init__(self) -> None:
        for name in _GRIPPER_KEYS:
            v = getattr(self, name)
            if not _is_int(v) or not 0 <= v <= GRIPPER_MAX_UM:
                raise ConfigError(
                    f"gripper {name}={v!r} must be an integer number of micrometres in [0, {GRIPPER_MAX_UM}] "
                    "(the Piper's stroke is 0..70 mm); read it from GetArmGripperMsgs() with the gripper there"
                )
        if self.open_um - self.closed_um < 1000:
            raise ConfigError(
                f"gripper open_um={self.open_um} must exceed closed_um={self.closed_um} by at least 1000 "
                "(1 mm); open the gripper fully and read the stroke again"
            )


@dataclass(frozen=True)
class CobotMagicConfig:
    """The parsed ``robot.toml`` (see the module docstring). ``cameras`` is passed through untouched."""

    can: dict[str, str]
    home: tuple[float, ...] = (0.0,) * 6 + (0.0,) + (0.0,) * 6 + (0.0,)
    homing_speed: float = 0.5  # rad/s, the bound on every joint while homing; the gripper: 1 /s
    homing_timeout_s: float = 20.0
    gripper: dict[str, GripperCalibration] = field(default_factory=dict)  # every arm's, from the file
    feedback_timeout_s: float = 0.1
    enable_timeout_s: float = 3.0
    estop: Literal["hold", "damped"] = "hold"
    speed_percent: int = 100  # MotionCtrl_2's move_spd_rate_ctrl
    cameras: dict[str, dict[str, Any]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for arm in ARMS:
            port = self.can.get(arm)
            if not isinstance(port, str) or not port:
                raise ConfigError(f'can.{arm} is missing; add {arm} = "can0" (the port\'s name) to [can]')
            if len(port) > 15:
                raise ConfigError(
                    f"can.{arm}={port!r} has {len(port)} characters; Linux names a network interface in at "
                    "most 15 (rename the port with the SDK's can_activate.sh, or choose a shorter name)"
                )
        if len(set(self.can[a] for a in ARMS)) != len(ARMS):
            raise ConfigError(f"[can] names a port twice ({dict(self.can)}); each arm has its own CAN port")
        if len(self.home) != 14 or not all(isinstance(v, float) and math.isfinite(v) for v in self.home):
            raise ConfigError(
                f"home.pose has {len(self.home)} values; it takes 14 finite numbers: per arm (left first) "
                "6 joints in rad and the gripper in 0..1"
            )
        from tvfdit.robots.cobotmagic.piper import JOINT_HIGH, JOINT_LOW

        for i, v in enumerate(self.home):
            lo, hi = (0.0, 1.0) if i % 7 == 6 else (JOINT_LOW[i % 7], JOINT_HIGH[i % 7])
            if not lo <= v <= hi:
                raise ConfigError(
                    f"home.pose[{i}]={v} is outside the Piper's range [{lo}, {hi}] for "
                    f"{'left' if i < 7 else 'right'} {'gripper' if i % 7 == 6 else f'joint {i % 7 + 1}'}"
                )
        _positive("home.max_speed", self.homing_speed, upper=3.0, why="the Piper's joints top out at 3 rad/s")
        _positive("home.timeout_s", self.homing_timeout_s, upper=HOMING_TIMEOUT_MAX_S,
                  why="a homing that has not arrived by then will not")  # fmt: skip
        _positive(
            "safety.feedback_timeout_s",
            self.feedback_timeout_s,
            upper=1.0,
            why="a watchdog this slow is no watchdog",
        )
        _positive("safety.enable_timeout_s", self.enable_timeout_s, upper=ENABLE_TIMEOUT_MAX_S,
                  why="the Piper enables its motors within seconds")  # fmt: skip
        if self.estop not in ("hold", "damped"):
            raise ConfigError(
                f'safety.estop={self.estop!r} must be "hold" (joints hold the measured position, motors on) '
                'or "damped" (the firmware\'s emergency stop: the arm sinks slowly)'
            )
        if not _is_int(self.speed_percent) or not 1 <= self.speed_percent <= 100:
            raise ConfigError(f"safety.speed_percent={self.speed_percent!r} must be an integer in 1..100")
        missing = [a for a in ARMS if a not in self.gripper]
        if missing:
            raise ConfigError(f"gripper calibration missing for {missing}; {_measure(missing[0])}")


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _measure(arm: str) -> str:
    return (f"measure the open and closed positions and write [gripper.{arm}] open_um = ..., closed_um = ... "
            "(micrometres, as the SDK reads them: docs/cobotmagic.md, step 3)")  # fmt: skip


def _positive(key: str, value: object, upper: float | None = None, why: str = "") -> None:
    ok = (
        isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value > 0
    )
    if not ok or (upper is not None and value > upper):
        bound = f" and at most {upper} ({why})" if upper is not None else ""
        raise ConfigError(f"{key}={value!r} must be a number > 0{bound}")


def _table(raw: dict[str, Any], key: str, source: str) -> dict[str, Any]:
    value = raw.get(key, {})
    if not isinstance(value, dict):
        raise ConfigError(f"{source}: {key} must be a table [{key}], not {type(value).__name__}")
    return value


def _known(table: dict[str, Any], keys: tuple[str, ...], where: str, source: str) -> None:
    for k in table:
        if k not in keys:
            raise ConfigError(
                f"{source}: unknown key {where}.{k}; known keys: {', '.join(keys)}.{did_you_mean(k, keys)}"
            )


def parse_config(raw: dict[str, Any], source: str = "<robot.toml>") -> CobotMagicConfig:
    """Check a ``robot.toml`` already read (``source`` names it in messages)."""
    _known(raw, _TABLES, "", source)
    can = _table(raw, "can", source)
    _known(can, ARMS, "can", source)
    home = _table(raw, "home", source)
    _known(home, _HOME_KEYS, "home", source)
    safety = _table(raw, "safety", source)
    _known(safety, _SAFETY_KEYS, "safety", source)
    grippers = _table(raw, "gripper", source)
    _known(grippers, ARMS, "gripper", source)
    calibration = {}
    for arm in ARMS:
        if arm not in grippers:
            raise ConfigError(f"{source}: [gripper.{arm}] is missing (no calibration); {_measure(arm)}")
        t = grippers[arm]
        if not isinstance(t, dict):
            raise ConfigError(f"{source}: gripper.{arm} must be a table [gripper.{arm}]")
        _known(t, _GRIPPER_KEYS, f"gripper.{arm}", source)
        absent = [k for k in _GRIPPER_KEYS if k not in t]
        if absent:
            raise ConfigError(f"{source}: gripper.{arm}.{absent[0]} is missing; {_measure(arm)}")
        try:
            calibration[arm] = GripperCalibration(**t)
        except ConfigError as err:
            raise ConfigError(f"{source}: [gripper.{arm}] {err}") from None
    cameras = _table(raw, "cameras", source)
    for name, table in cameras.items():
        if not isinstance(table, dict):
            raise ConfigError(f"{source}: cameras.{name} must be a table [cameras.{name}]")
    kwargs: dict[str, Any] = {"can": dict(can), "gripper": calibration, "cameras": dict(cameras)}
    if "pose" in home:
        pose = home["pose"]
        if not isinstance(pose, list) or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in pose
        ):
            raise ConfigError(f"{source}: home.pose must be a list of 14 numbers, not {pose!r}")
        kwargs["home"] = tuple(float(v) for v in pose)
    renames = {"max_speed": "homing_speed", "timeout_s": "homing_timeout_s"}
    kwargs.update({renames[k]: v for k, v in home.items() if k != "pose"})
    kwargs.update(safety)
    try:
        return CobotMagicConfig(**kwargs)
    except ConfigError as err:
        raise ConfigError(f"{source}: {err}") from None


def load_config(path: str | Path) -> CobotMagicConfig:
    """Read and check the ``robot.toml`` at ``path``."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"robot config {path} not found; start from the example: cp {EXAMPLE} {path}")
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: not valid TOML ({err}); fix the syntax at that line") from err
    return parse_config(raw, str(path))
