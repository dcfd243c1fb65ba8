"""Render the cameras a caller needs, at the size it needs, from a physics (no per-step 480x640 images).

The scene's shadows and multisampling are switched off in :func:`tvfdit.sim.scenes.load_physics`.

Software OpenGL (Mesa's llvmpipe, what a headless machine without a GPU renders with) transforms and
lights the arms' ~60k triangles on the thread that draws, so three cameras drawn one after the other
use one core. :class:`CameraRenderer` therefore draws each camera on a thread of its own, each with
its own GL context (MuJoCo releases the GIL while it renders): on 2 cores the three 224x224 images
took 30-32 ms instead of 51-56 ms (`tvfdit bench sim`, 2-core AVX-512 Xeon), pixel for pixel the same images.
"""

from __future__ import annotations

import os
import queue
import threading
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


def default_render_threads(n_cameras: int) -> int:
    """One drawing thread per camera on a machine with more than one core, else none (0)."""
    return n_cameras if n_cameras > 1 and (os.cpu_count() or 1) > 1 else 0


class _CameraThread:
    """A thread that owns one ``mujoco.Renderer`` (its GL context is current there only) and draws
    one camera whenever :meth:`submit` asks."""

    def __init__(self, model: Any, camera: str, size: tuple[int, int]) -> None:
        self.camera = camera
        self._jobs: queue.SimpleQueue = queue.SimpleQueue()
        self._results: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(
            target=self._run, args=(model, size), name=f"render-{camera}", daemon=True
        )
        self._thread.start()
        ok, err = self._results.get()  # the context is made in the thread: report its failure here
        if not ok:
            self._thread.join()
            raise err

    def _run(self, model: Any, size: tuple[int, int]) -> None:
        try:
            renderer = mujoco.Renderer(model, height=size[0], width=size[1])
        except Exception as exc:  # handed to the constructor, which raises it
            self._results.put((False, exc))
            return
        self._results.put((True, None))
        try:
            while (data := self._jobs.get()) is not None:
                try:
                    renderer.update_scene(data, camera=self.camera)
                    self._results.put((True, renderer.render()))
                except Exception as exc:  # raised by result()
                    self._results.put((False, exc))
        finally:
            renderer.close()  # in the thread whose context it is

    def submit(self, data: Any) -> None:
        self._jobs.put(data)

    def result(self) -> np.ndarray:
        ok, value = self._results.get()
        if not ok:
            raise value
        return value

    def close(self) -> None:
        if self._thread.is_alive():
            self._jobs.put(None)
            self._thread.join()


class CameraRenderer:
    """``render(physics) -> {camera: uint8 (H, W, 3)}`` for a fixed set of named cameras.

    ``threads``: ``None`` chooses :func:`default_render_threads`; ``0`` draws every camera in the
    calling thread with one ``mujoco.Renderer`` (one GL context and scene, reused for every camera);
    any other value draws each camera on a thread of its own (one GL context per camera), whatever
    the number.
    """

    def __init__(
        self, physics: Any, cameras: tuple[str, ...], image_size: tuple[int, int], threads: int | None = None
    ) -> None:
        model = physics.model.ptr
        known = camera_names(model)
        missing = [c for c in cameras if c not in known]
        if missing:
            raise ValueError(f"cameras {missing} are not in the scene; it has {known}")
        if threads is not None and threads < 0:
            raise ValueError(f"render threads must be >= 0 (0: render in the calling thread), got {threads}")
        h, w = image_size
        offh, offw = int(model.vis.global_.offheight), int(model.vis.global_.offwidth)
        if h > offh or w > offw:  # the offscreen buffer bounds the image; enlarge it before the context
            model.vis.global_.offheight, model.vis.global_.offwidth = max(h, offh), max(w, offw)
        self.cameras, self.image_size = tuple(cameras), (int(h), int(w))
        threads = default_render_threads(len(self.cameras)) if threads is None else int(threads)
        self._renderer: mujoco.Renderer | None = None
        self._workers: list[_CameraThread] = []
        if threads == 0:
            self._renderer = mujoco.Renderer(model, height=h, width=w)
        else:
            try:
                for cam in self.cameras:
                    self._workers.append(_CameraThread(model, cam, self.image_size))
            except Exception:
                self.close()
                raise

    @property
    def threads(self) -> int:
        """Drawing threads running now (0: the calling thread draws, or the renderer is closed)."""
        return len(self._workers)

    def render(self, physics: Any) -> dict[str, np.ndarray]:
        data = physics.data.ptr
        if self._workers:  # the physics must not step until every camera is drawn: wait for all
            for worker in self._workers:
                worker.submit(data)
            images, error = {}, None
            for worker in self._workers:
                try:
                    images[worker.camera] = worker.result()
                except Exception as exc:  # collect every result first, then raise
                    error = error or exc
            if error is not None:
                raise error
            return images
        if self._renderer is None:
            raise RuntimeError("CameraRenderer is closed")
        out = {}
        for cam in self.cameras:
            self._renderer.update_scene(data, camera=cam)
            out[cam] = self._renderer.render()  # (H, W, 3) uint8, a fresh array
        return out

    def close(self) -> None:
        """Free the GL contexts now (an EGL context freed at interpreter exit can raise)."""
        for worker in self._workers:
            worker.close()
        self._workers = []
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __del__(self) -> None:
        # not contextlib.suppress: at interpreter shutdown the module's globals may already be None
        try:  # noqa: SIM105
            self.close()
        except Exception:  # interpreter shutdown: the GL library may be gone
            pass
