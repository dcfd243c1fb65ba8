"""``tvfdit demo``: the whole system on one machine, offline.

Record scripted demonstrations in simulation -> build the frozen-feature cache -> train -> evaluate in
closed loop, and write ``<out>/report.json``, ``report.md``, plots and videos. Each stage is skipped
when its output is already complete, so an interrupted demo continues where it stopped.
"""

from __future__ import annotations

import contextlib
import json
import platform
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tvfdit.config import ConfigError
from tvfdit.pipeline import (  # the shared stages, also importable from here as before
    SIM_WEIGHTS,
    cache_stage,
    eval_stage,
    pretrain_stage,
    record_stage,
    stage_policy_config,
    train_prompt,
    train_stage,
)


@dataclass(frozen=True)
class DemoConfig:
    """The demo's stages: what to record, how long to train, how to evaluate, where to write.

    The policy is the preset ``preset`` (``tiny-demo``: ``tiny`` as it learns from random encoder
    weights) with ``policy_overrides`` (``KEY=VALUE``, as ``tvfdit train --set``).
    """

    out: Path = Path("runs/demo")
    task: str = "transfer_cube"
    preset: str = "tiny-demo"
    weights: str = "random"
    policy_overrides: tuple[str, ...] = ()
    episodes: int = 75  # recorded demonstrations
    # training micro-batches (with tiny-demo: 1500, val loss 0.0165 and 2 of 20 successes; 3000, 0.0091
    # and 9 of 20, on the same demonstrations)
    steps: int = 3000
    batch_size: int = 32
    lr: float = 3e-4
    prompt_variant: str = "detailed"  # the paper's prompt (c)
    eval_episodes: int = 20
    eval_seed: int = 100_000
    eval_max_steps: int | None = None  # None: the task's episode length
    query_every: int = 4
    videos: int = 2
    seed: int = 0
    compile: bool = True  # torch.compile the training step (about 1.5x faster on the CPU)
    record_workers: int = 0  # processes recording demonstrations at once; 0 = one per CPU core, up to 4
    approach_noise: float = 0.05  # metres: the expert's first waypoint above the cube is off by up to this
    # the top camera's field of view: at 112 px, the scene's 78 degrees show the 4 cm cube as ~4x4 pixels
    fovy: tuple[tuple[str, float], ...] = (("top", 45.0),)

    def __post_init__(self) -> None:
        from tvfdit.sim.aloha import normalize_fovy

        object.__setattr__(self, "out", Path(self.out))
        object.__setattr__(self, "fovy", normalize_fovy(self.fovy))
        object.__setattr__(self, "policy_overrides", tuple(self.policy_overrides))
        if self.record_workers < 0:
            raise ConfigError(
                f"DemoConfig.record_workers={self.record_workers} must be >= 0 (0: one per core)"
            )
        for name in ("episodes", "steps", "batch_size", "eval_episodes", "query_every"):
            if getattr(self, name) < 1:
                raise ConfigError(f"DemoConfig.{name}={getattr(self, name)} must be >= 1")
        if self.prompt_variant not in ("irrelevant", "concise", "detailed"):
            raise ConfigError(
                f"DemoConfig.prompt_variant={self.prompt_variant!r}: use irrelevant, concise or detailed"
            )
        demo_policy_config(self)  # a bad preset or override fails here, before anything is recorded


@contextlib.contextmanager
def _stage(name: str, timings: dict[str, float], log: Any) -> Iterator[None]:
    log(f"== {name}")
    t = time.perf_counter()
    yield
    timings[name] = time.perf_counter() - t
    log(f"== {name}: {timings[name]:.0f} s")


def demo_policy_config(cfg: DemoConfig, weights_folder: Path | None = None) -> Any:
    """The policy config the demo trains: the preset with the encoder weights and the overrides
    (:func:`~tvfdit.pipeline.stage_policy_config`; with ``weights="sim"``, ``weights_folder`` is the
    folder :func:`~tvfdit.pipeline.pretrain_stage` made)."""
    return stage_policy_config(cfg.preset, cfg.weights, cfg.policy_overrides, weights_folder)


def run_demo(cfg: DemoConfig, log: Any = print, progress: bool = True) -> dict[str, Any]:
    from tvfdit.data.lerobot_v3 import LeRobotV3Dataset
    from tvfdit.sim import prompt_variants
    from tvfdit.sim.prompts import per_episode

    out = cfg.out
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    folder = None
    if cfg.weights == SIM_WEIGHTS:
        with _stage("pretrain encoders on the simulator", timings, log):
            folder = pretrain_stage(cfg.preset, progress, log)
    policy_cfg = demo_policy_config(cfg, folder)
    prompt = prompt_variants(cfg.task)[cfg.prompt_variant]
    data_dir, train_dir, eval_dir = out / "dataset", out / "train", out / "eval"
    start = time.perf_counter()

    with _stage("record demonstrations", timings, log):
        expert = record_stage(
            cfg.task, data_dir, episodes=cfg.episodes, seed=cfg.seed, image_size=policy_cfg.image_size[0],
            approach_noise=cfg.approach_noise, fovy=cfg.fovy, workers=cfg.record_workers, progress=progress,
            log=log,
        )  # fmt: skip
    dataset = LeRobotV3Dataset(data_dir)
    prompts = train_prompt(cfg.task, data_dir, cfg.prompt_variant)

    with _stage("feature cache", timings, log):
        cache_stage(dataset, policy_cfg, prompts, cfg.seed, progress, log)

    with _stage("train", timings, log):
        history = train_stage(
            train_dir, policy_cfg, dataset, prompts, preset=cfg.preset, steps=cfg.steps,
            batch_size=cfg.batch_size, lr=cfg.lr, seed=cfg.seed, compile=cfg.compile, progress=progress, log=log,
        )  # fmt: skip

    with _stage("evaluate", timings, log):
        evaluation = eval_stage(
            train_dir / "policy", cfg.task, eval_dir, prompt,
            prompt_variant=cfg.prompt_variant if per_episode(cfg.task) else None, infer_seed=cfg.seed,
            episodes=cfg.eval_episodes,
            seed=cfg.eval_seed, videos=cfg.videos, query_every=cfg.query_every, max_steps=cfg.eval_max_steps,
            progress=progress,
        )  # fmt: skip

    report = _report(
        cfg,
        timings,
        time.perf_counter() - start,
        expert,
        len(dataset.episodes),
        history,
        evaluation,
        prompt,
        policy_cfg,
    )
    (out / "report.json").write_text(json.dumps(report, indent=2))
    (out / "report.md").write_text(_markdown(report))
    log(f"demo report: {out / 'report.md'} (JSON: {out / 'report.json'}); plots and videos in {eval_dir}")
    return report


def _losses(history: list[dict], kind: str) -> dict[str, Any] | None:
    recs = [r for r in history if r.get("kind") == kind]
    if not recs:
        return None
    return {
        "first_step": recs[0]["step"],
        "first": recs[0]["loss"],
        "last_step": recs[-1]["step"],
        "last": recs[-1]["loss"],
    }


def _report(cfg, timings, wall, expert, episodes, history, evaluation, prompt, policy_cfg) -> dict[str, Any]:
    import torch

    from tvfdit.hardware import cpu_name

    tried = len(expert.kept_seeds) + len(expert.failed_seeds)
    return {
        "task": cfg.task,
        "preset": cfg.preset,
        "encoder_weights": cfg.weights,
        "encoder_weights_note": "random-initialised frozen encoders (offline demo)"
        if cfg.weights == "random"
        else "pretrained" if cfg.weights == "pretrained"
        else (f"pretrained here on the simulator's renders (tvfdit pretrain), random: "
              f"{list(policy_cfg.encoder.random_towers) or 'none'}") if cfg.weights == SIM_WEIGHTS
        else f"pretrained, from the weights folder {cfg.weights}",
        "prompt": prompt,
        "prompt_variant": cfg.prompt_variant,
        "dataset": {
            "episodes": episodes,
            "expert_success_rate": expert.expert_success_rate if tried else None,  # None, not NaN, in JSON
            "expert_seeds_tried": tried,
            "approach_noise": cfg.approach_noise,
            "camera_fovy": dict(cfg.fovy),
        },
        "training": {
            "steps": cfg.steps,
            "batch_size": cfg.batch_size,
            "lr": cfg.lr,
            "chunk_size": policy_cfg.chunk_size,
            "state_dim": policy_cfg.state_dim,
            "patch_position": policy_cfg.adapter.patch_position,
            "readout_tokens": policy_cfg.readout.tokens if policy_cfg.readout is not None else 0,
            "action_patch": policy_cfg.expert.action_patch,
            "n_frames": policy_cfg.n_frames,
            "compile": cfg.compile,
            "train_loss": _losses(history, "train"),
            "val_loss": _losses(history, "val"),
        },
        "evaluation": {
            k: evaluation[k]
            for k in (
                "episodes",
                "successes",
                "success_rate",
                "success_rate_wilson95",
                "reward_stages",
                "stage_names",
                "failure_causes",
                "task_metrics_mean",
                "videos",
                "plots",
            )
        },
        "stage_seconds": timings,
        "wall_seconds": wall,
        "machine": {
            "platform": platform.platform(),
            "cpu": cpu_name(),
            "cpu_threads": torch.get_num_threads(),
            "cuda": torch.cuda.is_available(),
        },
        "paths": {"dataset": "dataset", "policy": "train/policy", "eval_report": "eval/report.md"},
    }


def _expert_line(d: dict[str, Any]) -> str:
    rate, tried = d["expert_success_rate"], d["expert_seeds_tried"]
    if rate is None:
        return "the scripted expert's success is not recorded in the dataset"
    return f"the scripted expert succeeded on {round(rate * tried)} of {tried} seeds, {100 * rate:.1f}%"


def _markdown(r: dict[str, Any]) -> str:
    from tvfdit.eval.evaluate import media_markdown

    e, t = r["evaluation"], r["training"]
    lo, hi = e["success_rate_wilson95"]
    lines = [
        f"# tvfdit demo: {r['task']}",
        "",
        f"- policy: `{r['preset']}` preset, encoders: **{r['encoder_weights_note']}**",
        f"- prompt ({r['prompt_variant']}): `{r['prompt']}`",
        f"- demonstrations: {r['dataset']['episodes']} ({_expert_line(r['dataset'])})",
    ]
    if t["train_loss"]:
        a = t["train_loss"]
        lines.append(
            f"- training: {t['steps']} steps x {t['batch_size']}; train loss {a['first']:.4f} -> {a['last']:.4f}"
        )
    if t["val_loss"]:
        v = t["val_loss"]
        lines.append(
            f"- validation loss {v['first']:.4f} (step {v['first_step']}) -> {v['last']:.4f} (step {v['last_step']})"
        )
    lines += [
        f"- **success {e['successes']}/{e['episodes']} = {e['success_rate']:.0%}** (95% Wilson interval {lo:.0%} - {hi:.0%})",
        "- top reward stage reached: "
        + ", ".join(f"{k} {e['stage_names'][k]}: {n}" for k, n in e["reward_stages"].items()),
        *(
            ["- failure causes: " + "; ".join(f"{c}: {n}" for c, n in e["failure_causes"].items())]
            if e["failure_causes"]
            else []
        ),
        *[f"- mean {k.replace('_', ' ')}: {v:.3g}" for k, v in e["task_metrics_mean"].items()],
        f"- wall time {r['wall_seconds'] / 60:.1f} min: "
        + ", ".join(f"{k} {v:.0f} s" for k, v in r["stage_seconds"].items()),
        f"- machine: {r['machine']['cpu']}, {r['machine']['cpu_threads']} torch threads"
        + (", CUDA" if r["machine"]["cuda"] else ""),
    ]
    lines += media_markdown(e["videos"], "eval")
    return "\n".join(lines) + "\n"
