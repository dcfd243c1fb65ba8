"""An experiment spec: the grid of tasks x methods x prompts x seeds that ``tvfdit experiment`` runs.

A spec is a TOML file (``experiments/paper.toml``, ``experiments/cpu-smoke.toml``)::

    [experiment]
    name = "cpu-smoke"
    device = "cpu"                       # cpu | cuda | auto
    tasks = ["transfer_cube", "insertion"]
    seeds = [0]                          # each policy is trained once per seed
    demonstrations = 20                  # recorded per task, from seed 0 on
    steps = 300                          # training steps per policy
    eval_episodes = 5                    # per evaluation, seeds eval_seed + i
    main_prompt = "detailed"             # the prompt of the methods table (the paper's (c))

    [[method]]                           # a row of the methods table
    name = "TVF-DiT"
    preset = "tiny-demo"

    [[method]]
    name = "Playback"
    playback = true                      # replays a recorded demonstration open-loop

    [prompt_study]                       # the training-prompt table and the cross-prompt matrix
    method = "TVF-DiT"
    train_prompts = ["irrelevant", "concise", "detailed"]
    eval_prompts = ["irrelevant", "concise", "detailed"]

    [[multitask]]                        # one policy trained on several tasks
    name = "TVF-DiT on both tasks"
    method = "TVF-DiT"
    tasks = ["transfer_cube", "insertion"]

Every key is checked: an unknown or mistyped key, a bad value or a missing one raises
:class:`~tvfdit.config.ConfigError` naming the key, the file and the fix.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import tomllib

from tvfdit.config import ConfigError, did_you_mean

PROMPT_VARIANTS = ("irrelevant", "concise", "detailed")
DEVICES = ("cpu", "cuda", "auto")


@dataclass(frozen=True)
class Method:
    """A row of the methods table: a policy preset trained and evaluated, or the playback baseline."""

    name: str
    preset: str | None = None
    weights: str | None = None  # None: the preset's default (random for the tiny presets)
    overrides: tuple[str, ...] = ()  # policy overrides KEY=VALUE, as tvfdit train --set
    playback: bool = False
    playback_episode: int = 0  # which recorded demonstration the playback replays

    @property
    def slug(self) -> str:
        return slugify(self.name)


@dataclass(frozen=True)
class PromptStudy:
    method: str
    train_prompts: tuple[str, ...]
    eval_prompts: tuple[str, ...]


@dataclass(frozen=True)
class MultiTask:
    name: str
    method: str
    tasks: tuple[str, ...]
    prompt: str = "detailed"

    @property
    def slug(self) -> str:
        return slugify(self.name)


@dataclass(frozen=True)
class ExperimentSpec:
    name: str
    tasks: tuple[str, ...]
    methods: tuple[Method, ...]
    device: str = "auto"
    seeds: tuple[int, ...] = (0,)
    demonstrations: int = 50
    steps: int = 3000
    batch_size: int = 32
    lr: float = 3e-4
    eval_episodes: int = 20
    eval_seed: int = 100_000
    query_every: int = 4
    eval_max_steps: int | None = None  # None: each task's episode length
    approach_noise: float = 0.05
    fovy: tuple[tuple[str, float], ...] = (("top", 45.0),)
    main_prompt: str = "detailed"
    videos: int = 0
    compile: bool = True
    prompt_study: PromptStudy | None = None
    multitask: tuple[MultiTask, ...] = ()
    source: str = ""  # the file it was read from, for messages

    def method(self, name: str) -> Method:
        for m in self.methods:
            if m.name == name:
                return m
        raise KeyError(name)


def slugify(name: str) -> str:
    """A folder name for a method or a multi-task line: lower case, runs of other characters -> ``-``."""
    out = "".join(c.lower() if c.isalnum() else "-" for c in name)
    return "-".join(p for p in out.split("-") if p) or "x"


# ---------------------------------------------------------------------------------------------- parsing

_EXPERIMENT_KEYS = {
    "name": str,
    "device": str,
    "tasks": list,
    "seeds": list,
    "demonstrations": int,
    "steps": int,
    "batch_size": int,
    "lr": float,
    "eval_episodes": int,
    "eval_seed": int,
    "query_every": int,
    "eval_max_steps": int,
    "approach_noise": float,
    "fovy": dict,
    "main_prompt": str,
    "videos": int,
    "compile": bool,
}
_METHOD_KEYS = {
    "name": str,
    "preset": str,
    "weights": str,
    "set": list,
    "playback": bool,
    "playback_episode": int,
}
_STUDY_KEYS = {"method": str, "train_prompts": list, "eval_prompts": list}
_MULTITASK_KEYS = {"name": str, "method": str, "tasks": list, "prompt": str}
_TOP_KEYS = ("experiment", "method", "prompt_study", "multitask")


class _Reader:
    """Checks one table of the spec: known keys, types, then hands out the values."""

    def __init__(self, source: str, where: str, table: Any, keys: dict[str, type]) -> None:
        self.source, self.where, self.keys = source, where, keys
        if not isinstance(table, dict):
            self.fail(
                f"[{where}] must be a table of keys, not {type(table).__name__}",
                "see the spec format in experiments/",
            )
        for key, value in table.items():
            if key not in keys:
                self.fail(
                    f"unknown key {where}.{key}",
                    f"known keys: {', '.join(keys)}.{did_you_mean(key, list(keys))}",
                )
            want = keys[key]
            ok = isinstance(value, want) and not (want is int and isinstance(value, bool))
            if want is float and isinstance(value, int) and not isinstance(value, bool):
                ok = True
            if not ok:
                self.fail(
                    f"{where}.{key} = {value!r} must be a {want.__name__}", f"write e.g. {_example(want)}"
                )
        self.table = table

    def fail(self, problem: str, fix: str) -> None:
        raise ConfigError(f"{self.source}: {problem}; {fix}")

    def get(self, key: str, default: Any = ...) -> Any:
        if key in self.table:
            value = self.table[key]
            return float(value) if self.keys[key] is float else value
        if default is ...:
            self.fail(
                f"{self.where}.{key} is missing", f"add {key} = {_example(self.keys[key])} to [{self.where}]"
            )
        return default


def _example(tp: type) -> str:
    return {str: '"..."', int: "1", float: "0.5", bool: "true", list: '["..."]', dict: "{ top = 45.0 }"}[tp]


def load_spec(path: str | Path) -> ExperimentSpec:
    """Read and check the experiment spec at ``path``."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"experiment spec {path} not found; the shipped specs are experiments/paper.toml and "
                          "experiments/cpu-smoke.toml")  # fmt: skip
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: not valid TOML ({err}); fix the syntax at that line") from err
    return parse_spec(raw, str(path))


def parse_spec(raw: dict[str, Any], source: str = "<spec>") -> ExperimentSpec:
    """Check a spec already read from TOML (``source`` names it in messages)."""
    from tvfdit.config import PRESETS
    from tvfdit.sim.names import TASKS

    for key in raw:
        if key not in _TOP_KEYS:
            raise ConfigError(f"{source}: unknown table [{key}]; known tables: {', '.join(_TOP_KEYS)}."
                              f"{did_you_mean(key, list(_TOP_KEYS))}")  # fmt: skip
    if "experiment" not in raw:
        raise ConfigError(
            f'{source}: no [experiment] table; start the file with [experiment] and name = "..."'
        )
    ex = _Reader(source, "experiment", raw["experiment"], _EXPERIMENT_KEYS)
    tasks = tuple(ex.get("tasks"))
    for t in tasks:
        if t not in TASKS:
            ex.fail(
                f"experiment.tasks names an unknown task {t!r}",
                f"tasks are {list(TASKS)}.{did_you_mean(str(t), TASKS)}",
            )
    if not tasks or len(set(tasks)) != len(tasks):
        ex.fail(
            f"experiment.tasks = {list(tasks)} must name each task once, at least one",
            "list the sim tasks to run",
        )
    device = ex.get("device", "auto")
    if device not in DEVICES:
        ex.fail(f"experiment.device = {device!r}", f"use one of {list(DEVICES)}")
    main_prompt = _variant(ex, "main_prompt", ex.get("main_prompt", "detailed"))
    seeds = tuple(ex.get("seeds", [0]))
    if not seeds or not all(isinstance(s, int) and s >= 0 for s in seeds):
        ex.fail(
            f"experiment.seeds = {list(seeds)} must be non-negative integers", "write e.g. seeds = [0, 1, 2]"
        )
    for key in ("demonstrations", "steps", "batch_size", "eval_episodes", "query_every", "eval_max_steps"):
        if ex.get(key, 1) < 1:
            ex.fail(f"experiment.{key} = {ex.get(key)} must be >= 1", f"set {key} to a positive number")
    fovy = tuple(sorted((str(k), float(v)) for k, v in ex.get("fovy", {"top": 45.0}).items()))

    methods_raw = raw.get("method", [])
    if not isinstance(methods_raw, list) or not methods_raw:
        raise ConfigError(f"{source}: no [[method]] tables; add at least one, e.g. [[method]] name = \"TVF-DiT\" "
                          "preset = \"tiny-demo\"")  # fmt: skip
    methods = []
    for i, m in enumerate(methods_raw):
        r = _Reader(source, f"method[{i}]", m, _METHOD_KEYS)
        playback = r.get("playback", False)
        preset = r.get("preset", None)
        if playback and preset is not None:
            r.fail(
                f"method[{i}] ({r.get('name')}) sets both playback and preset",
                "a playback row trains nothing: drop preset",
            )
        if not playback and preset is None:
            r.fail(
                f"method[{i}].preset is missing", f"add preset = one of {list(PRESETS)}, or playback = true"
            )
        if preset is not None and preset not in PRESETS:
            r.fail(
                f"method[{i}].preset = {preset!r} is unknown",
                f"presets are {list(PRESETS)}.{did_you_mean(preset, PRESETS)}",
            )
        weights = r.get("weights", None)
        if weights not in (None, "random", "pretrained"):
            r.fail(f"method[{i}].weights = {weights!r}", 'use "random" or "pretrained"')
        methods.append(
            Method(
                r.get("name"),
                preset,
                weights,
                tuple(r.get("set", [])),
                playback,
                r.get("playback_episode", 0),
            )
        )
    names = [m.name for m in methods]
    if len({m.slug for m in methods}) != len(methods):
        raise ConfigError(f"{source}: method names {names} must differ (also as folder names)")

    study = None
    if "prompt_study" in raw:
        r = _Reader(source, "prompt_study", raw["prompt_study"], _STUDY_KEYS)
        study = PromptStudy(
            _trained_method(r, "prompt_study.method", r.get("method"), methods),
            tuple(_variant(r, "prompt_study.train_prompts", v) for v in r.get("train_prompts")),
            tuple(_variant(r, "prompt_study.eval_prompts", v) for v in r.get("eval_prompts", [main_prompt])),
        )
    multitask = []
    for i, mt in enumerate(raw.get("multitask", [])):
        r = _Reader(source, f"multitask[{i}]", mt, _MULTITASK_KEYS)
        mt_tasks = tuple(r.get("tasks"))
        if len(mt_tasks) < 2 or any(t not in tasks for t in mt_tasks):
            r.fail(f"multitask[{i}].tasks = {list(mt_tasks)} must name two or more of experiment.tasks {list(tasks)}",
                   "list tasks the experiment records")  # fmt: skip
        multitask.append(
            MultiTask(
                r.get("name"),
                _trained_method(r, f"multitask[{i}].method", r.get("method"), methods),
                mt_tasks,
                _variant(r, f"multitask[{i}].prompt", r.get("prompt", main_prompt)),
            )
        )
    return ExperimentSpec(
        name=ex.get("name"),
        tasks=tasks,
        methods=tuple(methods),
        device=device,
        seeds=seeds,
        demonstrations=ex.get("demonstrations", 50),
        steps=ex.get("steps", 3000),
        batch_size=ex.get("batch_size", 32),
        lr=ex.get("lr", 3e-4),
        eval_episodes=ex.get("eval_episodes", 20),
        eval_seed=ex.get("eval_seed", 100_000),
        query_every=ex.get("query_every", 4),
        eval_max_steps=ex.get("eval_max_steps", None),
        approach_noise=ex.get("approach_noise", 0.05),
        fovy=fovy,
        main_prompt=main_prompt,
        videos=ex.get("videos", 0),
        compile=ex.get("compile", True),
        prompt_study=study,
        multitask=tuple(multitask),
        source=source,
    )


def _variant(r: _Reader, key: str, value: Any) -> str:
    if value not in PROMPT_VARIANTS:
        r.fail(f"{key} names prompt variant {value!r}", f"use one of {list(PROMPT_VARIANTS)}")
    return value


def _trained_method(r: _Reader, key: str, name: str, methods: list[Method]) -> str:
    trained = [m.name for m in methods if not m.playback]
    if name not in trained:
        r.fail(f"{key} = {name!r} is not a trained [[method]]", f"use one of {trained}")
    return name


def spec_dict(spec: ExperimentSpec) -> dict[str, Any]:
    """The spec as plain JSON-able data (stored in results.json)."""
    from dataclasses import asdict

    return asdict(spec)
