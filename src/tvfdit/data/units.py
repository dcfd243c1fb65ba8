"""Joint and gripper units of imported episodes, checked against the robot's description.

The policy takes joints in rad and grippers normalised to 0 (closed) .. 1 (open), as the robot's
:class:`~tvfdit.runtime.robot.RobotDescription` says. Recordings from other collectors may hold the
gripper in the SDK's units (the Piper's stroke in micrometres, 0..70000) or joints in degrees; trained
as they come, such a dataset teaches the policy silently wrong. :func:`check_units` refuses values a
robot cannot have and names the fix; :func:`map_gripper` maps a gripper range ``LO,HI`` to 0..1.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from tvfdit.data.errors import DatasetError

# a value may pass a limit by this share of the joint's range (sensor noise, a gripper squeezed shut)
LIMIT_MARGIN = 0.25


class UnitsError(DatasetError):
    """Joint or gripper values that the robot's limits rule out: probably other units."""


def gripper_columns(joint_names: Sequence[str]) -> list[int]:
    """The columns of the grippers (joints whose name ends in ``gripper``)."""
    return [i for i, name in enumerate(joint_names) if name.endswith("gripper")]


def parse_gripper_range(text: str) -> tuple[float, float]:
    """``"LO,HI"`` -> ``(LO, HI)``: the raw gripper values meaning closed (0) and open (1)."""
    from tvfdit.config import ConfigError

    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        raise ConfigError(
            f"--gripper-range {text!r}: give the closed and the open value as LO,HI, e.g. 0,70000"
        ) from None
    if lo == hi:
        raise ConfigError(f"--gripper-range {text!r}: closed and open must differ")
    return lo, hi


def map_gripper(values: np.ndarray, columns: Sequence[int], gripper_range: tuple[float, float]) -> np.ndarray:
    """``values`` (T, A) with the gripper ``columns`` mapped from ``LO..HI`` to 0..1 (a copy)."""
    lo, hi = gripper_range
    out = np.array(values, dtype=np.float32, copy=True)
    cols = list(columns)
    out[:, cols] = (out[:, cols] - lo) / (hi - lo)
    return out


def _unit_guess(top: float) -> str:
    if top >= 1000:
        return "look like micrometres (the Piper SDK's gripper stroke)"
    if top >= 10:
        return "look like millimetres"
    return "are not normalised"


def check_units(
    values: dict[str, np.ndarray], description: Any, source: str, gripper_mapped: bool = False
) -> None:
    """:class:`UnitsError` naming ``source``, the values and the fix when a column of ``values``
    (``{feature: (T, A)}``, the features of ``description``'s joints) lies outside the joint's limits
    widened by :data:`LIMIT_MARGIN` of its range."""
    names = list(description.joint_names)
    low = np.asarray(description.joint_low, dtype=np.float64)
    high = np.asarray(description.joint_high, dtype=np.float64)
    margin = LIMIT_MARGIN * (high - low)
    grippers = gripper_columns(names)
    for feature, array in values.items():
        a = np.asarray(array, dtype=np.float64)
        if a.ndim != 2 or a.shape[1] != len(names) or len(a) == 0:
            continue  # not this robot's joint layout: nothing to check it against
        vmin, vmax = np.nanmin(a, axis=0), np.nanmax(a, axis=0)
        bad = [i for i in range(len(names)) if vmin[i] < low[i] - margin[i] or vmax[i] > high[i] + margin[i]]
        bad_grippers = [i for i in bad if i in grippers]
        if bad_grippers:
            lo, hi = float(vmin[bad_grippers].min()), float(vmax[bad_grippers].max())
            fix = (
                "check --gripper-range (LO is closed, HI open)"
                if gripper_mapped
                else f"pass --gripper-range {lo:g},{hi:g} (the closed and open values) to map them to 0..1"
            )
            raise UnitsError(
                f"{source}: {feature} gripper values {lo:g}..{hi:g} ({', '.join(names[i] for i in bad_grippers)}) "
                f"{_unit_guess(max(abs(lo), abs(hi)))}; {description.name}'s grippers are 0 (closed)..1 (open): {fix}"
            )
        if bad:
            i = bad[0]
            unit = (
                "look like degrees"
                if max(abs(vmin[i]), abs(vmax[i])) > 2 * np.pi
                else "are beyond its limits"
            )
            raise UnitsError(
                f"{source}: {feature} values of {names[i]} reach {vmin[i]:g}..{vmax[i]:g} and {unit} "
                f"({low[i]:g}..{high[i]:g} rad on {description.name}); convert them to rad, or give the "
                "--robot-type of the robot that recorded them"
            )
