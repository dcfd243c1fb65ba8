"""The paper's laboratory tasks on the bimanual ViperX scene: ``tube_cleaning`` (Task 1),
``tube_arrangement`` (Task 2) and its prompted variant ``tube_arrangement_hole``, ``powder_transfer``
(Task 3).

Each task is a module with one :class:`~tvfdit.sim.lab.base.LabTask`: its objects (MJCF bodies added
to gym-aloha's arms and table, :func:`~tvfdit.sim.lab.base.compose_scene`), the seed -> initial
poses sampler, the reward stages (a :class:`~tvfdit.sim.lab.base.Progress` that latches them), the
scripted expert's waypoint plan, and the paper's prompts. :mod:`tvfdit.sim.scenes` reaches them by
name through :func:`get_lab_task`, so the rest of the simulator treats them as it treats
``transfer_cube`` and ``insertion``.
"""

from __future__ import annotations

import importlib
from functools import cache
from typing import Any

# task -> (module, attribute) of its LabTask
_MODULES = {
    "tube_cleaning": ("tvfdit.sim.lab.tube_cleaning", "TASK"),
    "tube_arrangement": ("tvfdit.sim.lab.tube_arrangement", "TASK"),
    "tube_arrangement_hole": ("tvfdit.sim.lab.tube_arrangement", "TASK_HOLE"),
    "powder_transfer": ("tvfdit.sim.lab.powder_transfer", "TASK"),
}


@cache
def get_lab_task(name: str) -> Any:
    """The :class:`~tvfdit.sim.lab.base.LabTask` called ``name``."""
    if name not in _MODULES:
        raise ValueError(f"unknown lab task {name!r}; lab tasks: {list(_MODULES)}")
    module, attr = _MODULES[name]
    return getattr(importlib.import_module(module), attr)
