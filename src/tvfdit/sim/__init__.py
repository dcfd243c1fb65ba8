"""Simulation: the bimanual ALOHA MuJoCo scenes of ``gym-aloha``, scripted experts, recording.

Rooms: ``scenes`` (tasks, seed -> object poses, physics), ``meshes`` (light drawn twins of the fine
meshes, the physics untouched), ``render`` (cameras at the size asked),
``aloha`` (the simulated robot: :class:`~tvfdit.sim.aloha.AlohaSim`, the runtime's robot protocol),
``expert`` (scripted waypoint experts on the mocap scenes, replayed in the joint scenes),
``prompts`` (three prompt variants per task), ``record`` (LeRobotDataset v3 recording with resume).
This package knows nothing of the policy. Names below are imported lazily (MuJoCo is heavy).

Rendering is headless: ``MUJOCO_GL`` defaults to ``egl`` on Linux unless it is already set.
"""

from __future__ import annotations

import os
import sys

from tvfdit._lazy import lazy_getattr

if sys.platform.startswith("linux"):
    os.environ.setdefault("MUJOCO_GL", "egl")


def load_triton_first() -> None:
    """Load Triton's native library (shipped with CUDA builds of torch) before dm_control's GL stack.

    Triton's library and the Mesa EGL driver that dm_control loads each carry their own LLVM; when
    Triton comes second (torch imports it lazily, e.g. on the first ``torch.compile`` or ``torch._dynamo``
    use) the process segfaults. Loaded first, both work. :mod:`tvfdit.sim.scenes` calls it before it
    imports dm_control, so importing the package itself stays light (the CLI reads the task names).
    """
    import contextlib
    import importlib.util

    if importlib.util.find_spec("triton") is not None:
        with contextlib.suppress(Exception):  # a broken Triton only matters to GPU compilation
            importlib.import_module("triton")


_EXPORTS = {
    "TASKS": "names",
    "object_poses": "scenes",
    "SimConfig": "aloha",
    "AlohaSim": "aloha",
    "make_sim": "aloha",
    "ScriptedExpert": "expert",
    "ExpertEpisode": "expert",
    "plan_waypoints": "expert",
    "interpolate_waypoints": "expert",
    "PROMPTS": "prompts",
    "prompt_variants": "prompts",
    "RecordConfig": "record",
    "record_dataset": "record",
}

__all__ = sorted(_EXPORTS)

__getattr__ = lazy_getattr("tvfdit.sim", _EXPORTS)
