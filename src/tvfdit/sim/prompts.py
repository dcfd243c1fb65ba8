"""Task prompts in the paper's three granularities: (a) task-irrelevant, (b) concise, (c) detailed.

A recorded dataset stores the concise prompt as each episode's task and all three variants in
``meta/prompts.json``; :func:`prompt_mapping` turns them into the ``task -> prompt`` mapping that
``tvfdit.data.SampleConfig(prompt=...)`` takes, so training can pick a granularity.
"""

from __future__ import annotations

import json
from pathlib import Path

VARIANTS = ("irrelevant", "concise", "detailed")
IRRELEVANT = "this is a test sentence that is not related to the robot's task."  # the paper's prompt (a)
DEFAULT_VARIANT = "concise"

PROMPTS: dict[str, dict[str, str]] = {
    "transfer_cube": {
        "irrelevant": IRRELEVANT,
        "concise": "transfer the cube",
        "detailed": "pick up the red cube with the right arm and hand it over to the left arm",
    },
    "insertion": {
        "irrelevant": IRRELEVANT,
        "concise": "insert the peg into the socket",
        "detailed": (
            "pick up the red peg with the right arm and the blue socket with the left arm, "
            "then insert the peg into the socket in mid-air"
        ),
    },
}

PROMPTS_FILE = "meta/prompts.json"


def prompt_variants(task: str, seed: int | None = None) -> dict[str, str]:
    """``{"irrelevant": ..., "concise": ..., "detailed": ...}`` for a sim task; for a task whose
    prompts name a per-episode choice (``tube_arrangement_hole``: the target hole), those of
    ``seed``'s episode (``seed=None``: the task's general wording)."""
    from tvfdit.sim import scenes

    if task in scenes.LAB_TASKS:
        return scenes.lab_task(task).prompt_variants(seed)
    if task not in PROMPTS:
        raise ValueError(
            f"no prompts for task {task!r}; tasks with prompts: {list(PROMPTS) + list(scenes.LAB_TASKS)}"
        )
    return dict(PROMPTS[task])


def per_episode(task: str) -> bool:
    """Whether ``task``'s prompts depend on the episode's seed (they name a per-episode choice)."""
    from tvfdit.sim import scenes

    return task in scenes.LAB_TASKS and bool(getattr(scenes.lab_task(task), "per_episode_prompts", False))


def episode_task(task: str, seed: int) -> str:
    """The task string a recorded episode of ``seed`` stores: its concise prompt."""
    return prompt_variants(task, seed if per_episode(task) else None)[DEFAULT_VARIANT]


def prompts_json(task: str, seeds: list[int] | tuple[int, ...] = ()) -> dict:
    """What ``meta/prompts.json`` holds: the variants and, per variant, the episode-task -> prompt map
    (over the episodes of ``seeds`` where the prompts name a per-episode choice)."""
    variants = prompt_variants(task)
    sources = [prompt_variants(task, s) for s in seeds] if per_episode(task) else [variants]
    mappings: dict[str, dict[str, str]] = {v: {} for v in variants}
    for per_seed in sources:
        for v, p in per_seed.items():
            mappings[v][per_seed[DEFAULT_VARIANT]] = p
    return {
        "task": task,
        "episode_task_variant": DEFAULT_VARIANT,
        "per_episode": per_episode(task),
        "variants": variants,
        "mappings": mappings,
    }


def prompt_mapping(root: str | Path, variant: str) -> dict[str, str]:
    """``episode task -> prompt`` of ``variant`` for the dataset at ``root`` (for ``SampleConfig(prompt=...)``)."""
    path = Path(root) / PROMPTS_FILE
    if not path.exists():
        raise FileNotFoundError(f"{path} not found; datasets recorded by 'tvfdit sim record' have it")
    mappings = json.loads(path.read_text())["mappings"]
    if variant not in mappings:
        raise ValueError(f"{path} has prompt variants {list(mappings)}, not {variant!r}")
    return dict(mappings[variant])
