"""Which robot a policy was trained for, and the check that it drives only that robot (numpy-free).

A checkpoint's ``config.json`` records the robot of its training data as ``robot`` (:func:`robot_record`
of a :class:`~tvfdit.runtime.robot.RobotDescription`: name, joint names, limits, speed limits, control
rate, cameras). The robot comes from the dataset's ``meta/info.json``: ``robot_type`` (``aloha`` from
``tvfdit sim record`` and ``tvfdit convert``; the recorded robot's description name, ``cobotmagic``, from
``tvfdit record``) names a known description, whose joints and limits are taken; ``fps`` is the control
rate. :func:`check_robot` refuses a checkpoint on another robot unless a cross-embodiment run is asked for.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from tvfdit.config import ConfigError

LIMIT_TOLERANCE = 1e-3  # rad (or normalised gripper): joint limits closer than this are the same
CROSS_EMBODIMENT_FLAG = "--cross-embodiment"


class EmbodimentError(ConfigError):
    """A checkpoint trained for one robot is about to drive another."""


class UnknownEmbodimentWarning(UserWarning):
    """A checkpoint does not record the robot it was trained for (saved before tvfdit recorded it)."""


def robot_record(description: Any) -> dict[str, Any]:
    """A :class:`~tvfdit.runtime.robot.RobotDescription` as a checkpoint's ``robot`` (JSON)."""
    d = description
    return {
        "name": d.name,
        "joint_names": list(d.joint_names),
        "joint_low": [float(v) for v in d.joint_low],
        "joint_high": [float(v) for v in d.joint_high],
        "max_velocity": [float(v) for v in d.max_velocity],
        "control_hz": float(d.control_hz),
        "cameras": list(d.cameras),
        "image_size": list(d.image_size),
    }


def known_robots() -> dict[str, Callable[..., Any]]:
    """``robot_type -> description factory`` of the robots tvfdit knows (each takes ``control_hz=``)."""
    from tvfdit.robots.cobotmagic.piper import piper_description
    from tvfdit.runtime.robot import aloha_description

    return {"aloha": aloha_description, "cobotmagic": piper_description}


def dataset_robot(info: Mapping[str, Any], cameras: Sequence[str] = ()) -> dict[str, Any] | None:
    """The robot that recorded a dataset, from its ``meta/info.json`` (None: it names none).

    A known ``robot_type`` gives its description's joints and limits; an unknown one its name and the
    action's joint names, without limits. ``cameras``: the policy's cameras (what it was trained on)."""
    name = info.get("robot_type")
    if not name:
        return None
    fps = float(info.get("fps") or 50.0)
    factory = known_robots().get(str(name))
    if factory is not None:
        record = robot_record(factory(control_hz=fps))
    else:
        names = (info.get("features", {}).get("action") or {}).get("names")
        record = {"name": str(name), "control_hz": fps}
        if isinstance(names, list) and all(isinstance(n, str) for n in names):
            record["joint_names"] = names
    if cameras:
        record["cameras"] = list(cameras)
    record.pop("image_size", None)  # the policy's own image size is in its config
    return record


def training_robot(infos: Sequence[Mapping[str, Any]], cameras: Sequence[str] = ()) -> dict[str, Any] | None:
    """The robot every dataset of a run was recorded on (None: one names none, or they differ)."""
    records = [dataset_robot(info, cameras) for info in infos]
    if not records or any(r is None for r in records):
        return None
    return records[0] if all(r == records[0] for r in records[1:]) else None


def robot_differences(saved: Mapping[str, Any], description: Any) -> list[str]:
    """How the robot a checkpoint records differs from ``description``: its name, its joint names, its
    joint limits (``[]``: the same robot)."""
    out = []
    if saved.get("name") != description.name:
        out.append(f"robot {saved.get('name')!r}, not {description.name!r}")
    names = saved.get("joint_names")
    if names is not None and tuple(names) != tuple(description.joint_names):
        out.append(f"joints {list(names)[:3]}..., not {list(description.joint_names)[:3]}...")
    elif names is not None:
        for key in ("joint_low", "joint_high"):
            want, have = saved.get(key), getattr(description, key)
            if want is None or len(want) != len(have):
                continue
            off = [n for n, a, b in zip(names, want, have) if abs(float(a) - float(b)) > LIMIT_TOLERANCE]
            if off:
                out.append(f"{key} of {off[:3]} differ")
    return out


def check_robot(checkpoint_meta: Any, description: Any, allow_cross_embodiment: bool = False) -> list[str]:
    """Refuse to drive ``description`` (a :class:`~tvfdit.runtime.robot.RobotDescription`) with a
    checkpoint (its :class:`~tvfdit.models.checkpoint_meta.CheckpointMeta`) trained for another robot:
    :class:`EmbodimentError` naming both robots and :data:`CROSS_EMBODIMENT_FLAG`. With
    ``allow_cross_embodiment`` the differences are returned instead (``[]``: the same robot). A checkpoint
    that records no robot gives an :class:`UnknownEmbodimentWarning` and ``[]``."""
    saved = checkpoint_meta.robot
    if saved is None:
        warnings.warn(
            f"{checkpoint_meta.path} does not record the robot it was trained for (saved before tvfdit "
            f"recorded it): not checked against {description.name!r}; make sure it was trained on this robot",
            UnknownEmbodimentWarning,
            stacklevel=2,
        )
        return []
    differences = robot_differences(saved, description)
    if differences and not allow_cross_embodiment:
        raise EmbodimentError(
            f"{checkpoint_meta.path} was trained on the robot {saved.get('name')!r}, and this is "
            f"{description.name!r} ({'; '.join(differences)}); run a checkpoint trained on "
            f"{description.name!r}, or pass {CROSS_EMBODIMENT_FLAG} to run this one on it on purpose"
        )
    return differences
