"""An experiment spec: the grid of tasks x methods x prompts x seeds that ``tvfdit experiment`` runs.

A spec is a TOML file (``experiments/paper.toml``, ``experiments/cpu-smoke.toml``,
``experiments/cpu-lab.toml``)::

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
    weights = "sim"                      # random | pretrained | sim (pretrained here: tvfdit pretrain)

    [[method]]
    name = "Playback"
    playback = true                      # replays a recorded demonstration open-loop

    [prompt_study]                       # the training-prompt table and the cross-prompt matrix
    method = "TVF-DiT"
    tasks = ["transfer_cube"]            # default: experiment.tasks; may name others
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

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import tomllib

from tvfdit.config import ConfigError, did_you_mean
from tvfdit.pipeline import SIM_WEIGHTS

PROMPT_VARIANTS = ("irrelevant", "concise", "detailed")
DEVICES = ("cpu", "cuda", "auto")
SEED_LIMIT = 2**32  # the simulator's object poses draw from np.random.RandomState(seed): seeds in [0, 2**32)


@dataclass(frozen=True)
class Method:
    """A row of the methods table: a policy preset trained and evaluated, or the playback baseline."""

    name: str
    preset: str | None = None
    # None: the preset's default (random for the tiny presets); "sim": pretrained here (tvfdit pretrain)
    weights: str | None = None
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
    tasks: tuple[str, ...] = ()  # where it trains and evaluates (parse_spec: experiment.tasks by default)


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
_STUDY_KEYS = {"method": str, "tasks": list, "train_prompts": list, "eval_prompts": list}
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
            if want is float and not math.isfinite(value):
                self.fail(
                    f"{where}.{key} = {value!r} must be a finite number",
                    f"write e.g. {key} = {_example(want)}",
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
        raise ConfigError(f"experiment spec {path} not found; the shipped specs are experiments/paper.toml, "
                          "experiments/cpu-smoke.toml and experiments/cpu-lab.toml")  # fmt: skip
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: not valid TOML ({err}); fix the syntax at that line") from err
    return parse_spec(raw, str(path))


def parse_spec(raw: dict[str, Any], source: str = "<spec>") -> ExperimentSpec:
    """Check a spec already read from TOML (``source`` names it in messages)."""
    from tvfdit.config import PRESETS

    for key in raw:
        if key not in _TOP_KEYS:
            raise ConfigError(f"{source}: unknown table [{key}]; known tables: {', '.join(_TOP_KEYS)}."
                              f"{did_you_mean(key, list(_TOP_KEYS))}")  # fmt: skip
    if "experiment" not in raw:
        raise ConfigError(
            f'{source}: no [experiment] table; start the file with [experiment] and name = "..."'
        )
    ex = _Reader(source, "experiment", raw["experiment"], _EXPERIMENT_KEYS)
    tasks = _tasks(ex, "experiment.tasks", ex.get("tasks"))
    device = ex.get("device", "auto")
    if device not in DEVICES:
        ex.fail(f"experiment.device = {device!r}", f"use one of {list(DEVICES)}")
    main_prompt = _variant(ex, "main_prompt", ex.get("main_prompt", "detailed"))
    seeds = tuple(ex.get("seeds", [0]))
    if not seeds or not all(_is_int(s) and 0 <= s < SEED_LIMIT for s in seeds):
        ex.fail(f"experiment.seeds = {list(seeds)} must be integers in [0, 2**32), at least one",
                "write e.g. seeds = [0, 1, 2]")  # fmt: skip
    _no_duplicates(ex, "experiment.seeds", seeds, "each seed trains its own policies: list each once")
    for key in ("demonstrations", "steps", "batch_size", "eval_episodes", "query_every", "eval_max_steps"):
        if ex.get(key, 1) < 1:
            ex.fail(f"experiment.{key} = {ex.get(key)} must be >= 1", f"set {key} to a positive number")
    if not ex.get("lr", 3e-4) > 0:
        ex.fail(f"experiment.lr = {ex.get('lr')} must be > 0", "write e.g. lr = 3e-4")
    if not ex.get("approach_noise", 0.05) >= 0:
        ex.fail(f"experiment.approach_noise = {ex.get('approach_noise')} must be >= 0",
                "write e.g. approach_noise = 0.05 (0: the expert's exact approach)")  # fmt: skip
    if ex.get("videos", 0) < 0:
        ex.fail(f"experiment.videos = {ex.get('videos')} must be >= 0", "write e.g. videos = 2 (0: none)")
    eval_seed, eval_episodes = ex.get("eval_seed", 100_000), ex.get("eval_episodes", 20)
    if not 0 <= eval_seed <= SEED_LIMIT - eval_episodes:
        ex.fail(f"experiment.eval_seed = {eval_seed} must be in [0, 2**32 - eval_episodes] (episode i uses "
                "eval_seed + i)", "write e.g. eval_seed = 100000")  # fmt: skip
    fovy = _fovy(ex, ex.get("fovy", {"top": 45.0}))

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
        if weights not in (None, "random", "pretrained", SIM_WEIGHTS):
            r.fail(f"method[{i}].weights = {weights!r}", 'use "random", "pretrained" or "sim"')
        if weights == SIM_WEIGHTS and preset is not None:
            _check_sim_weights(r, f"method[{i}].weights", preset)
        overrides = tuple(r.get("set", []))
        if preset is not None:
            _check_overrides(r, f"method[{i}].set", preset, weights, overrides)
        elif overrides:
            r.fail(f"method[{i}].set applies to a playback row, which has no policy", "drop set")
        episode = r.get("playback_episode", 0)
        demonstrations = ex.get("demonstrations", 50)
        if not 0 <= episode < demonstrations:
            r.fail(f"method[{i}].playback_episode = {episode} is not a recorded demonstration (the spec "
                   f"records {demonstrations}, episodes 0 .. {demonstrations - 1})",
                   f"write a playback_episode in 0 .. {demonstrations - 1}")  # fmt: skip
        methods.append(Method(r.get("name"), preset, weights, overrides, playback, episode))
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
            _tasks(r, "prompt_study.tasks", r.get("tasks", list(tasks))),
        )
    multitask = []
    for i, mt in enumerate(raw.get("multitask", [])):
        r = _Reader(source, f"multitask[{i}]", mt, _MULTITASK_KEYS)
        mt_tasks = tuple(r.get("tasks"))
        if len(mt_tasks) < 2 or any(t not in tasks for t in mt_tasks):
            r.fail(f"multitask[{i}].tasks = {list(mt_tasks)} must name two or more of experiment.tasks {list(tasks)}",
                   "list tasks the experiment records")  # fmt: skip
        _no_duplicates(r, f"multitask[{i}].tasks", mt_tasks, "list each task once")
        line = MultiTask(
            r.get("name"),
            _trained_method(r, f"multitask[{i}].method", r.get("method"), methods),
            mt_tasks,
            _variant(r, f"multitask[{i}].prompt", r.get("prompt", main_prompt)),
        )
        for j, other in enumerate(multitask):
            if other.slug == line.slug:
                r.fail(f"multitask[{i}].name = {line.name!r} is multitask[{j}]'s {other.name!r} (also as a "
                       "folder name)", "give each [[multitask]] a name of its own")  # fmt: skip
            if (other.method, set(other.tasks), other.prompt) == (line.method, set(line.tasks), line.prompt):
                r.fail(f"multitask[{i}] trains what multitask[{j}] ({other.name!r}) trains: {line.method} on "
                       f"{list(line.tasks)} with the {line.prompt} prompt", "drop the duplicate [[multitask]]")  # fmt: skip
        multitask.append(line)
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


def _tasks(r: _Reader, key: str, values: list[Any]) -> tuple[str, ...]:
    """``values`` as sim task names: each known, each once, at least one."""
    from tvfdit.sim.names import TASKS

    for t in values:
        if t not in TASKS:
            r.fail(
                f"{key} names an unknown task {t!r}", f"tasks are {list(TASKS)}.{did_you_mean(str(t), TASKS)}"
            )
    if not values or len(set(values)) != len(values):
        r.fail(f"{key} = {list(values)} must name each task once, at least one", "list the sim tasks to run")
    return tuple(values)


def _check_sim_weights(r: _Reader, key: str, preset: str) -> None:
    """``weights = "sim"`` needs a shrunk preset whose towers ``tvfdit pretrain`` builds."""
    from tvfdit.config import SMALL_PRESETS
    from tvfdit.pipeline import sim_pretrain_config

    if preset not in SMALL_PRESETS:
        r.fail(f'{key} = "sim" with preset {preset!r}, which has real pretrained weights',
               f'use weights = "pretrained" for it, or a shrunk preset ({", ".join(SMALL_PRESETS)})')  # fmt: skip
    try:
        sim_pretrain_config(preset)
    except ConfigError as err:
        r.fail(f'{key} = "sim": {err}', 'use weights = "random" for this preset')


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _no_duplicates(r: _Reader, key: str, values: tuple[Any, ...], fix: str) -> None:
    seen = set()
    for v in values:
        if v in seen:
            r.fail(f"{key} = {list(values)} names {v!r} twice (two cells would share one folder)", fix)
        seen.add(v)


def _fovy(r: _Reader, fovy: dict[str, Any]) -> tuple[tuple[str, float], ...]:
    """``experiment.fovy`` as sorted ``(camera, degrees)`` pairs: scene cameras, degrees in (0, 180)."""
    from tvfdit.sim.names import SCENE_CAMERAS

    for cam, deg in fovy.items():
        if cam not in SCENE_CAMERAS:
            r.fail(f"experiment.fovy names camera {cam!r}, which the scenes do not have",
                   f"cameras are {list(SCENE_CAMERAS)}.{did_you_mean(cam, SCENE_CAMERAS)}")  # fmt: skip
        number = isinstance(deg, int | float) and not isinstance(deg, bool)
        if not (number and 0.0 < deg < 180.0):
            r.fail(f"experiment.fovy.{cam} = {deg!r} must be a field of view in degrees, in (0, 180)",
                   f"write e.g. fovy = {{ {cam} = 45.0 }}")  # fmt: skip
    return tuple(sorted((cam, float(deg)) for cam, deg in fovy.items()))


def _check_overrides(r: _Reader, key: str, preset: str, weights: str | None, items: tuple[Any, ...]) -> None:
    """Apply ``set`` to the preset now, so a bad override is refused before anything runs."""
    from tvfdit.config import default_weights, get_preset

    for item in items:
        if not isinstance(item, str) or "=" not in item:
            r.fail(
                f"{key} has {item!r}, which is not a KEY=VALUE string", 'write e.g. set = ["chunk_size=50"]'
            )
    if weights == SIM_WEIGHTS:  # checked at random weights: the folder is built when the grid runs
        weights = "random"
    try:
        get_preset(preset, weights=weights or default_weights(preset)).with_overrides(items)
    except ConfigError as err:
        r.fail(f"{key}: {err}", "fix or drop that override (the keys are PolicyConfig's fields)")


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
