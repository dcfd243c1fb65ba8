"""The simulator's task names, importable without MuJoCo (the command line lists them)."""

from __future__ import annotations

GENERIC_TASKS = ("transfer_cube", "insertion")  # gym-aloha's scenes
# the paper's lab tasks (tvfdit.sim.lab); tube_arrangement_hole names the target hole in its prompt
LAB_TASKS = ("tube_cleaning", "tube_arrangement", "tube_arrangement_hole", "powder_transfer")
TASKS = GENERIC_TASKS + LAB_TASKS
# the cameras of every scene (tvfdit.sim.aloha.SimConfig.cameras may name any of them)
SCENE_CAMERAS = ("top", "angle", "front_close", "left_pillar", "right_pillar", "left_wrist", "right_wrist")
