"""Run an experiment spec's grid, cell by cell, resumably.

Layout under ``--out`` (the sim-pretrained encoders of a ``weights = "sim"`` method go where
``tvfdit pretrain`` keeps them, keyed by its config's hash, and are built once before the cells)::

    data/<task>-<size>px/            recorded demonstrations (and their feature caches), shared by cells
    train/<method>--<tasks>--<prompt>--seed<k>/   a trained policy (checkpoints, policy/)
    eval/<cell>/                     an evaluation: report.json, report.md, plots; result.json when done
    results.json, tables.md, success.png

A cell is one evaluation: a policy (a method trained on some tasks with a training prompt and a
seed) or the playback baseline, evaluated on one task with one evaluation prompt. ``result.json`` is
written last and atomically, so a cell with one is finished and a rerun skips it; a killed run
continues inside the unfinished cell (recording and training resume from what they left).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tvfdit.experiment.spec import ExperimentSpec, Method
from tvfdit.fsio import write_json
from tvfdit.pipeline import SIM_WEIGHTS


@dataclass(frozen=True)
class TrainCell:
    """A policy to train: ``method`` on ``tasks`` with the ``prompt`` variant, from ``seed``."""

    method: Method
    tasks: tuple[str, ...]
    prompt: str
    seed: int

    @property
    def slug(self) -> str:
        return f"{self.method.slug}--{'+'.join(self.tasks)}--{self.prompt}--seed{self.seed}"


@dataclass(frozen=True)
class Cell:
    """One evaluation of the grid. ``train`` is None for the playback baseline."""

    method: Method
    task: str
    eval_prompt: str
    train: TrainCell | None = None
    multitask: str | None = None  # the multi-task line's name

    @property
    def slug(self) -> str:
        if self.train is None:
            return f"{self.method.slug}--{self.task}--episode{self.method.playback_episode}"
        return f"{self.train.slug}--on-{self.task}--eval-{self.eval_prompt}"

    @property
    def train_prompt(self) -> str | None:
        return self.train.prompt if self.train is not None else None

    @property
    def seed(self) -> int | None:
        return self.train.seed if self.train is not None else None


def plan_cells(spec: ExperimentSpec) -> list[Cell]:
    """Every cell of the grid, in the order they run (the cells of one policy together)."""
    cells: list[Cell] = []
    study = spec.prompt_study
    for m in spec.methods:
        if m.playback:
            cells += [Cell(m, task, spec.main_prompt) for task in spec.tasks]
            continue
        studied = study is not None and study.method == m.name
        tasks = dict.fromkeys((*spec.tasks, *(study.tasks if studied else ())))
        for task in tasks:
            # the methods table's policy (experiment.tasks), then the study's training prompts (its tasks)
            in_study = studied and task in study.tasks
            main = (spec.main_prompt,) if task in spec.tasks else ()
            for tp in dict.fromkeys((*main, *(study.train_prompts if in_study else ()))):
                for seed in spec.seeds:
                    train = TrainCell(m, (task,), tp, seed)
                    evals = dict.fromkeys((tp, *(study.eval_prompts if in_study else ())))
                    cells += [Cell(m, task, ep, train) for ep in evals]
    for mt in spec.multitask:
        for seed in spec.seeds:
            train = TrainCell(spec.method(mt.method), mt.tasks, mt.prompt, seed)
            cells += [Cell(train.method, task, mt.prompt, train, multitask=mt.name) for task in mt.tasks]
    return cells


def cell_record(
    cell: Cell, report: dict[str, Any], wall: float, towers: dict[str, list[str]] | None = None
) -> dict[str, Any]:
    """What results.json keeps of a finished cell; ``towers``: the policy's encoder towers that load
    pretrained weights and those that are random (:func:`~tvfdit.pipeline.tower_weights`; None for
    the playback baseline)."""
    from tvfdit.config import default_weights

    m = cell.method
    return {
        "cell": cell.slug,
        "method": cell.method.name,
        "kind": "playback" if cell.train is None else "policy",
        "preset": cell.method.preset,
        "encoder_weights": None if m.playback else m.weights or default_weights(m.preset),
        "pretrained_towers": towers["pretrained"] if towers is not None else [],
        "random_towers": towers["random"] if towers is not None else [],
        "multitask": cell.multitask,
        "trained_on": list(cell.train.tasks) if cell.train is not None else [],
        "task": cell.task,
        "train_prompt": cell.train_prompt,
        "eval_prompt": cell.eval_prompt,
        "seed": cell.seed,
        "successes": report["successes"],
        "episodes": report["episodes"],
        "success_rate": report["success_rate"],
        "wilson95": report["success_rate_wilson95"],
        "reward_stages": report["reward_stages"],
        "stage_names": report.get("stage_names", {}),
        "failure_causes": report.get("failure_causes", {}),
        "task_metrics_mean": report.get("task_metrics_mean", {}),
        "eval_seconds": wall,
        "report": f"eval/{cell.slug}/report.md",
    }


class ExperimentRunner:
    """Runs the cells of ``spec`` under ``out`` (see the module text); :meth:`run` returns the records."""

    def __init__(self, spec: ExperimentSpec, out: str | Path, log: Callable[[str], None] = print,
                 progress: bool = True) -> None:  # fmt: skip
        self.spec, self.out, self.log, self.progress = spec, Path(out), log, progress
        self.cells = plan_cells(spec)
        self._sim_folders: dict[str, Path] = {}  # the sim-pretrained weights, by pretrain config hash

    # ------------------------------------------------------------------ paths
    def data_dir(self, task: str, size: int) -> Path:
        return self.out / "data" / f"{task}-{size}px"

    def result_path(self, cell: Cell) -> Path:
        return self.out / "eval" / cell.slug / "result.json"

    def done(self, cell: Cell) -> bool:
        return self.result_path(cell).is_file()

    # ------------------------------------------------------------------ the grid
    def run(self) -> list[dict[str, Any]]:
        self.out.mkdir(parents=True, exist_ok=True)
        todo = [c for c in self.cells if not self.done(c)]
        self.log(f"experiment {self.spec.name}: {len(self.cells)} cells, {len(self.cells) - len(todo)} done, "
                 f"{len(todo)} to run")  # fmt: skip
        # the sim-pretrained encoders first, once per pretrain config, shared by every cell that needs them
        for method in dict.fromkeys(c.method for c in todo if c.train is not None):
            if method.weights == SIM_WEIGHTS:
                self.sim_weights(method)
        for i, cell in enumerate(todo, 1):
            self.log(f"[{i}/{len(todo)}] {cell.slug}")
            t0 = time.perf_counter()
            report = self._playback(cell) if cell.train is None else self._evaluate(cell)
            towers = None if cell.train is None else self._towers(cell.method)
            write_json(self.result_path(cell), cell_record(cell, report, time.perf_counter() - t0, towers))
        return self.records()

    def records(self) -> list[dict[str, Any]]:
        """The finished cells' records, in grid order."""
        return [json.loads(self.result_path(c).read_text()) for c in self.cells if self.done(c)]

    # ------------------------------------------------------------------ stages
    def sim_weights(self, method: Method) -> Path:
        """The folder of ``method``'s sim-pretrained encoders, built (or resumed) on first use: once per
        pretrain config, so the presets that share a ViT share one stage and one folder."""
        from tvfdit.pipeline import pretrain_stage, sim_pretrain_config

        key = sim_pretrain_config(method.preset).hash()
        if key not in self._sim_folders:
            self.log(f"== sim-pretrained encoders for {method.preset} (pretrain config {key})")
            t0 = time.perf_counter()
            command = f"tvfdit experiment {self.spec.source} (method {method.name!r})"
            self._sim_folders[key] = pretrain_stage(method.preset, self.progress, self.log, command=command)
            self.log(
                f"== sim-pretrained encoders: {self._sim_folders[key]}, {time.perf_counter() - t0:.0f} s"
            )
        return self._sim_folders[key]

    def policy_config(self, method: Method, build: bool = True) -> Any:
        """The policy config ``method`` trains, as the demo builds it (:func:`~tvfdit.pipeline.stage_policy_config`);
        with ``weights = "sim"`` from the folder :meth:`sim_weights` builds, or, ``build=False``, checked at
        random weights without building it (for what does not depend on the weights: the image size)."""
        from tvfdit.config import default_weights
        from tvfdit.pipeline import stage_policy_config

        weights = method.weights or default_weights(method.preset)
        folder = self.sim_weights(method) if weights == SIM_WEIGHTS and build else None
        return stage_policy_config(method.preset, weights, method.overrides, folder)

    def _towers(self, method: Method) -> dict[str, list[str]]:
        from tvfdit.pipeline import tower_weights

        return tower_weights(self.policy_config(method))

    def dataset(self, task: str, size: int) -> Path:
        """The task's demonstrations at ``size`` px, recorded on first use."""
        from tvfdit.pipeline import record_stage

        data = self.data_dir(task, size)
        record_stage(
            task, data, episodes=self.spec.demonstrations, seed=0, image_size=size,
            approach_noise=self.spec.approach_noise, fovy=self.spec.fovy, progress=self.progress, log=self.log,
        )  # fmt: skip
        return data

    def _train(self, train: TrainCell) -> Path:
        """The policy dir of ``train``, trained (or resumed) on first use: on its task's
        demonstrations, or on every task's of a multi-task line (one dataset each, each with its own
        prompts and feature cache)."""
        from tvfdit.data.lerobot_v3 import LeRobotV3Dataset
        from tvfdit.pipeline import cache_stage, train_prompt, train_stage
        from tvfdit.train.datasets import DatasetSpec

        policy_cfg = self.policy_config(train.method)
        run_dir = self.out / "train" / train.slug
        if (run_dir / "policy" / "model.safetensors").exists():
            return run_dir / "policy"
        specs = []
        for task in train.tasks:
            data = self.dataset(task, policy_cfg.image_size[0])
            dataset = LeRobotV3Dataset(data)
            prompt = train_prompt(task, data, train.prompt)
            cache_stage(dataset, policy_cfg, prompt, train.seed, self.progress, self.log)
            specs.append(DatasetSpec(dataset, prompt, "auto"))
        dataset, prompt = (specs[0].dataset, specs[0].prompt) if len(specs) == 1 else (specs, None)
        train_stage(
            run_dir, policy_cfg, dataset, prompt, preset=train.method.preset, steps=self.spec.steps,
            batch_size=self.spec.batch_size, lr=self.spec.lr, seed=train.seed, compile=self.spec.compile,
            accelerator=self._accelerator(), progress=self.progress, log=self.log,
        )  # fmt: skip
        return run_dir / "policy"

    def _accelerator(self) -> Any:
        if self.spec.device != "cpu":
            return None  # accelerate picks the GPU if there is one
        from accelerate import Accelerator

        return Accelerator(cpu=True)

    def _eval_device(self) -> str:
        """The spec's device (``auto``: CUDA when present), where the policies are evaluated."""
        from tvfdit.hardware import resolve_device

        return str(resolve_device(self.spec.device))

    def _evaluate(self, cell: Cell) -> dict[str, Any]:
        from tvfdit.pipeline import eval_stage
        from tvfdit.sim import prompt_variants

        assert cell.train is not None
        policy = self._train(cell.train)
        return eval_stage(
            policy, cell.task, self.out / "eval" / cell.slug, prompt_variants(cell.task)[cell.eval_prompt],
            prompt_variant=cell.eval_prompt, infer_seed=cell.train.seed, episodes=self.spec.eval_episodes,
            seed=self.spec.eval_seed, videos=self.spec.videos, query_every=self.spec.query_every,
            max_steps=self.spec.eval_max_steps,
            device=self._eval_device(), progress=self.progress,
        )  # fmt: skip

    def _playback(self, cell: Cell) -> dict[str, Any]:
        from tvfdit.eval.evaluate import EvalConfig
        from tvfdit.eval.playback import playback_episodes

        sizes = sorted(
            {self.policy_config(m, build=False).image_size[0] for m in self.spec.methods if not m.playback}
        ) or [112]
        data = self.dataset(cell.task, sizes[0])
        config = EvalConfig(
            task=cell.task, episodes=self.spec.eval_episodes, seed=self.spec.eval_seed, videos=self.spec.videos,
            fovy=self.spec.fovy,
        )  # fmt: skip
        return playback_episodes(
            data, cell.method.playback_episode, config, self.out / "eval" / cell.slug, progress=self.progress
        )
