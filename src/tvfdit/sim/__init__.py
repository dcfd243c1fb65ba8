"""Simulation: the bimanual ALOHA MuJoCo scenes of ``gym-aloha``, scripted experts, recording.

Rooms: ``scenes`` (tasks, seed -> object poses, physics), ``render`` (cameras at the size asked),
``aloha`` (the simulated robot: :class:`~tvfdit.sim.aloha.AlohaSim`, the runtime's robot protocol),
``expert`` (scripted waypoint experts on the mocap scenes, replayed in the joint scenes),
``prompts`` (three prompt variants per task), ``record`` (LeRobotDataset v3 recording with resume).
This package knows nothing of the policy. Names below are imported lazily (MuJoCo is heavy).

Rendering is headless: ``MUJOCO_GL`` defaults to ``egl`` on Linux unless it is already set.
"""

from __future__ import annotations

import importlib
import os
import sys
from typing import Any

if sys.platform.startswith("linux"):
    os.environ.setdefault("MUJOCO_GL", "egl")

_EXPORTS = {
    "TASKS": "scenes",
    "object_poses": "scenes",
    "SimConfig": "aloha",
    "AlohaSim": "aloha",
    "make_sim": "aloha",
    "ExpertConfig": "expert",
    "ExpertEpisode": "expert",
    "plan_waypoints": "expert",
    "run_expert": "expert",
    "PROMPTS": "prompts",
    "prompt_variants": "prompts",
    "RecordConfig": "record",
    "record_dataset": "record",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"tvfdit.sim.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'tvfdit.sim' has no attribute {name!r}")
