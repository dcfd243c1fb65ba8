"""``tvfdit demo``: the whole system on one machine, offline.

Record scripted demonstrations in simulation -> build the frozen-feature cache -> train -> evaluate in
closed loop, and write ``<out>/report.json``, ``report.md``, plots and videos. Each stage is skipped
when its output is already complete, so an interrupted demo continues where it stopped.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import platform
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tvfdit.config import ConfigError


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


SIM_WEIGHTS = "sim"  # DemoConfig.weights: encoders pretrained here on the simulator (tvfdit pretrain)


def demo_policy_config(cfg: DemoConfig, weights_folder: Path | None = None) -> Any:
    """The policy config the demo trains: the preset with the encoder weights and the overrides.
    With ``weights="sim"``, ``weights_folder`` is the folder :func:`pretrain_stage` made: its towers
    load from it and the preset's towers it does not hold stay random, named in
    ``encoder.random_towers`` (and so in the checkpoint and the report). Without the folder yet, the
    config is checked at random weights."""
    from tvfdit.config import get_preset, preset_with_weights

    if cfg.weights != SIM_WEIGHTS:
        return preset_with_weights(cfg.preset, cfg.weights, cfg.policy_overrides)
    if weights_folder is None:
        return preset_with_weights(cfg.preset, "random", cfg.policy_overrides)
    held = {p.name for p in Path(weights_folder).iterdir() if p.is_dir()}
    random = [t for t in get_preset(cfg.preset).encoder.towers if t not in held]
    overrides = (*cfg.policy_overrides, f"encoder.random_towers={json.dumps(random)}")
    return preset_with_weights(cfg.preset, str(weights_folder), overrides)


def pretrain_stage(preset: str, progress: bool = True, log: Any = print) -> Path:
    """The sim-pretrained encoders of ``preset`` (``tvfdit pretrain``'s defaults), built where
    ``tvfdit pretrain`` keeps them (keyed by the config's hash) if they are not there yet; every stage
    of it resumes."""
    from tvfdit.pretrain.run import PretrainConfig, run_pretrain

    cfg = PretrainConfig(preset=preset)
    return run_pretrain(cfg, command=f"tvfdit demo --weights sim --preset {preset}", progress=progress, log=log)


def record_stage(
    task: str,
    data_dir: Path,
    *,
    episodes: int,
    seed: int,
    image_size: int,
    approach_noise: float,
    fovy: tuple[tuple[str, float], ...],
    workers: int = 0,
    progress: bool = True,
    log: Any = print,
) -> Any:
    """Record ``episodes`` scripted demonstrations of ``task`` into ``data_dir`` (resumably), or reuse
    the dataset there; the :class:`~tvfdit.sim.record.RecordResult` (seeds kept and failed)."""
    from tvfdit.sim import RecordConfig, record_dataset
    from tvfdit.sim.aloha import normalize_fovy
    from tvfdit.sim.record import RecordResult

    rec_cfg = RecordConfig(
        task=task, episodes=episodes, out=data_dir, seed=seed, image_size=image_size,
        approach_noise=approach_noise, fovy=fovy,
    )  # fmt: skip
    if (data_dir / "meta" / "info.json").exists():
        log(f"dataset {data_dir} exists: reusing it")
        info = json.loads((data_dir / "meta" / "info.json").read_text())
        ours = info.get("tvfdit", {})  # what `tvfdit sim record` wrote: seeds kept and failed
        recorded = normalize_fovy(ours.get("record_config", {}).get("fovy") or ())
        if recorded != rec_cfg.fovy:
            log(f"note: {data_dir} was recorded with fovy {dict(recorded)}, not {dict(rec_cfg.fovy)}; "
                "training and evaluation use the recording's")  # fmt: skip
        return RecordResult(data_dir, ours.get("episode_seeds", []), ours.get("expert_failed_seeds", []))
    workers = workers or min(os.cpu_count() or 1, 4)
    return record_dataset(rec_cfg, resume=True, progress=progress, workers=workers)


def train_prompt(task: str, data_dir: Path, variant: str) -> Any:
    """What a policy of ``task`` trains on for the prompt ``variant``: the task's prompt, or, where the
    prompt names a per-episode choice, the dataset's ``episode task -> prompt`` mapping."""
    from tvfdit.sim import prompt_variants
    from tvfdit.sim.prompts import per_episode, prompt_mapping

    return prompt_mapping(data_dir, variant) if per_episode(task) else prompt_variants(task)[variant]


def cache_stage(
    dataset: Any, policy_cfg: Any, prompt: Any, seed: int, progress: bool = True, log: Any = print
) -> None:
    """Build (or verify) the frozen-feature cache next to ``dataset`` for ``policy_cfg``'s encoders
    (nothing for an encoder that cannot be cached: SmolVLM2 trains online)."""
    import torch

    from tvfdit.data.feature_cache import build_cache, default_cache_root
    from tvfdit.data.windows import SampleConfig, TrainingSamples
    from tvfdit.train.trainer import seeded_policy

    if not policy_cfg.encoder.per_frame_features:
        return
    samples = TrainingSamples(dataset, SampleConfig.from_policy(policy_cfg, prompt=prompt), load_images=False)
    policy = seeded_policy(policy_cfg, seed)  # the trainer builds the same encoders from this seed
    device = "cuda" if torch.cuda.is_available() else "cpu"
    build_cache(
        samples,
        policy.encoders.to(device),
        policy_cfg,
        default_cache_root(dataset.root),
        progress=progress,
        log=log,
    )
    del policy


def train_stage(
    train_dir: Path,
    policy_cfg: Any,
    dataset: Any,
    prompt: Any,
    *,
    preset: str,
    steps: int,
    batch_size: int,
    lr: float,
    seed: int,
    compile: bool,
    accelerator: Any = None,
    progress: bool = True,
    log: Any = print,
) -> list[dict]:
    """Train (or resume, or reuse) the policy under ``train_dir`` with the preset's recipe; the
    training history (also ``train_dir/demo_history.json``)."""
    from tvfdit.train.config import get_train_preset
    from tvfdit.train.trainer import Trainer

    recipe = get_train_preset(preset)
    tcfg = dataclasses.replace(
        recipe, steps=steps, batch_size=batch_size, lr=lr, seed=seed, compile=compile,
        checkpoint_every=0 if steps < 1000 else (steps // 4 // recipe.grad_accum) * recipe.grad_accum,
        val_every=max(steps // 10, 1),
    )  # fmt: skip
    if (train_dir / "policy" / "model.safetensors").exists():
        log(f"trained policy {train_dir / 'policy'} exists: reusing it")
        return json.loads((train_dir / "demo_history.json").read_text())
    trainer = Trainer(
        tcfg, policy_cfg, dataset, train_dir, prompt=prompt, cache="auto", resume=True,
        accelerator=accelerator, progress=progress, log=log,
    )  # fmt: skip
    history = trainer.fit()
    (train_dir / "demo_history.json").write_text(json.dumps(history))
    return history


def eval_stage(
    policy_dir: Path,
    task: str,
    eval_dir: Path,
    prompt: str,
    *,
    prompt_variant: str | None,
    infer_seed: int,
    episodes: int,
    seed: int,
    videos: int,
    query_every: int,
    max_steps: int | None,
    device: str | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Evaluate the policy in ``policy_dir`` on ``task`` in closed loop (``prompt``, or each episode's
    prompt of ``prompt_variant``), writing the report under ``eval_dir``."""
    from tvfdit.eval.evaluate import EvalConfig, evaluate, recorded_scene
    from tvfdit.eval.rollout import RolloutConfig
    from tvfdit.models.checkpoint_meta import read_checkpoint_meta
    from tvfdit.runtime.policy_io import load_inference

    infer = load_inference(policy_dir, seed=infer_seed, device=device)
    rcfg = RolloutConfig(prompt=prompt, query_every=query_every, max_steps=max_steps)
    ecfg = EvalConfig(
        task=task, episodes=episodes, seed=seed, videos=videos, prompt_variant=prompt_variant,
        **recorded_scene(policy_dir),
    )  # fmt: skip
    meta = read_checkpoint_meta(policy_dir).summary()
    return evaluate(infer, infer.spec, rcfg, ecfg, eval_dir, meta=meta, progress=progress)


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
