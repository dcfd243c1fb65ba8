"""Render the cameras a caller needs, at the size it needs, from a physics (no per-step 480x640 images).

One ``mujoco.Renderer`` (one GL context and scene) per image size, reused for every camera and step.
The scene's shadows and multisampling are switched off in :func:`tvfdit.sim.scenes.load_physics`.
"""

from __future__ import annotations

import contextlib
from typing import Any

import mujoco
import numpy as np


def camera_names(model: Any) -> list[str]:
    """The cameras of a ``mujoco.MjModel``, in id order."""
    return [model.camera(i).name for i in range(model.ncam)]


def set_camera_fovy(physics: Any, fovy: dict[str, float]) -> None:
    """Replace the vertical field of view (degrees) of the named cameras of ``physics``."""
    model = physics.model.ptr
    known = camera_names(model)
    for cam, deg in fovy.items():
        if cam not in known:
            raise ValueError(f"fovy names camera {cam!r}, which is not in the scene; it has {known}")
        model.cam_fovy[known.index(cam)] = deg


class CameraRenderer:
    """``render(physics) -> {camera: uint8 (H, W, 3)}`` for a fixed set of named cameras."""

    def __init__(self, physics: Any, cameras: tuple[str, ...], image_size: tuple[int, int]) -> None:
        model = physics.model.ptr
        known = camera_names(model)
        missing = [c for c in cameras if c not in known]
        if missing:
            raise ValueError(f"cameras {missing} are not in the scene; it has {known}")
        h, w = image_size
        offh, offw = int(model.vis.global_.offheight), int(model.vis.global_.offwidth)
        if h > offh or w > offw:  # the offscreen buffer bounds the image; enlarge it before the context
            model.vis.global_.offheight, model.vis.global_.offwidth = max(h, offh), max(w, offw)
        self.cameras, self.image_size = tuple(cameras), (int(h), int(w))
        self._renderer = mujoco.Renderer(model, height=h, width=w)

    def render(self, physics: Any) -> dict[str, np.ndarray]:
        out = {}
        for cam in self.cameras:
            self._renderer.update_scene(physics.data.ptr, camera=cam)
            out[cam] = self._renderer.render()  # (H, W, 3) uint8, a fresh array
        return out

    def close(self) -> None:
        """Free the GL context now (an EGL context freed at interpreter exit can raise)."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __del__(self) -> None:
        with contextlib.suppress(Exception):  # interpreter shutdown: the GL library may be gone
            self.close()
