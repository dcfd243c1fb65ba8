"""``--camera NAME=DATASET_KEY`` of ``tvfdit train``, ``cache`` and ``eval``: which dataset camera
feeds which policy camera.

Given, the names become the policy's camera list, in the order given (``--camera top=cam_high
--camera left_wrist=cam_left_wrist`` trains a two-camera policy). Not given, the policy's cameras read
the ALOHA keys (``top`` -> ``observation.images.cam_high``, ...). A key may be written in full or
without its ``observation.images.`` prefix. Cameras are never matched by their order in the dataset:
a swapped pair would train without complaint and fail on the robot.
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping, Sequence
from typing import Any

from tvfdit.config import ConfigError, did_you_mean

VIDEO_PREFIX = "observation.images."


def add_camera_option(
    p: argparse.ArgumentParser, target: str = "DATASET_KEY", text: str | None = None
) -> None:
    p.add_argument(
        "--camera", action="append", default=[], metavar=f"NAME={target}", dest="cameras",
        help=text or "feed the policy's camera NAME from the dataset's camera (repeatable; the names given "
        "become the policy's cameras): --camera top=cam_high --camera left_wrist=cam_left_wrist. "
        "Default: top, left_wrist, right_wrist from cam_high, cam_left_wrist, cam_right_wrist",
    )  # fmt: skip


def parse_cameras(items: Sequence[str]) -> dict[str, str]:
    """``["top=cam_high", ...]`` -> ``{"top": "cam_high", ...}`` in order; :class:`ConfigError` when
    one is not ``NAME=KEY`` or a name comes twice."""
    out: dict[str, str] = {}
    for item in items:
        name, sep, key = (s.strip() for s in item.partition("="))
        if not sep or not name or not key:
            raise ConfigError(f"--camera {item!r}: write NAME=DATASET_KEY, e.g. --camera top=cam_high")
        if name in out:
            raise ConfigError(f"--camera names the policy camera {name!r} twice ({out[name]!r}, {key!r})")
        out[name] = key
    return out


def with_cameras(policy_config: Any, mapping: Mapping[str, str], overrides: Sequence[str] = ()) -> Any:
    """``policy_config`` with the cameras ``mapping`` names (unchanged when it is empty)."""
    if not mapping:
        return policy_config
    if any(item.partition("=")[0].strip() == "cameras" for item in overrides):
        raise ConfigError("--camera and --set cameras=... both set the policy's cameras; use --camera alone")
    return policy_config.replace(cameras=tuple(mapping))


def short(key: str) -> str:
    return key.removeprefix(VIDEO_PREFIX)


def _suggestion(camera_keys: Sequence[str]) -> str:
    """``--camera top=cam_high ...`` for a dataset's cameras (ALOHA names where the key is ALOHA's)."""
    from tvfdit.data.windows import ALOHA_CAMERAS

    names = {key: cam for cam, key in ALOHA_CAMERAS}
    return " ".join(f"--camera {names.get(k, short(k))}={short(k)}" for k in camera_keys)


def dataset_cameras(policy_config: Any, dataset: Any, mapping: Mapping[str, str]) -> dict[str, str]:
    """Policy camera -> dataset key for every camera of ``policy_config``: ``mapping``'s (short keys
    completed) or the ALOHA default. :class:`~tvfdit.data.errors.MissingFeatureError` naming the
    dataset's cameras and the ``--camera`` fix when a camera is not in ``dataset``."""
    from tvfdit.data.errors import MissingFeatureError
    from tvfdit.data.windows import ALOHA_CAMERAS

    keys = list(dataset.camera_keys)
    have = ", ".join(short(k) for k in keys) or "none"
    out: dict[str, str] = {}
    for name, key in mapping.items():
        full = key if key in keys else VIDEO_PREFIX + key
        if full not in keys:
            hint = did_you_mean(short(key), [short(k) for k in keys])
            raise MissingFeatureError(
                f"--camera {name}={key}: the dataset {dataset.root} has no camera {key!r}; its cameras are "
                f"{have}.{hint}"
            )
        out[name] = full
    default = dict(ALOHA_CAMERAS)
    for cam in policy_config.cameras:
        out.setdefault(cam, default.get(cam, ""))
    missing = [cam for cam in policy_config.cameras if out[cam] not in keys]
    if missing:
        wanted = ", ".join(f"{cam} <- {short(out[cam]) or '?'}" for cam in missing)
        raise MissingFeatureError(
            f"the dataset {dataset.root} has the cameras {have}, but the policy's cameras "
            f"{list(policy_config.cameras)} need {wanted}; say which dataset camera feeds each policy "
            f"camera with --camera NAME=DATASET_KEY, e.g. {_suggestion(keys)} (the policy then has those "
            "cameras only)"
        )
    return {cam: out[cam] for cam in policy_config.cameras}
