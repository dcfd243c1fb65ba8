"""The stages that ``tvfdit demo`` and ``tvfdit experiment`` share, each resumable: the sim-pretrained
encoders, recording, the feature cache, training, closed-loop evaluation; and the policy config a
stage trains, from a preset, its encoder weights and overrides.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any

SIM_WEIGHTS = "sim"  # encoder weights pretrained here on the simulator's renders (tvfdit pretrain)


def sim_pretrain_config(preset: str) -> Any:
    """The :class:`~tvfdit.pretrain.run.PretrainConfig` whose weights ``weights="sim"`` means for
    ``preset``: ``tvfdit pretrain``'s defaults. Its hash keys the weights folder, so presets that
    share a ViT (``tiny``, ``tiny-demo``, ``dinov3-smollm2-tiny``) share one set; a preset that cannot
    be pretrained here raises :class:`~tvfdit.config.ConfigError` saying why."""
    from tvfdit.pretrain.run import PretrainConfig

    return PretrainConfig(preset=preset)


def pretrain_stage(preset: str, progress: bool = True, log: Any = print, command: str | None = None) -> Path:
    """The sim-pretrained encoders of ``preset`` (:func:`sim_pretrain_config`), built where
    ``tvfdit pretrain`` keeps them (keyed by the config's hash) if they are not there yet; every stage
    of it resumes. ``command`` goes into the manifest (default: the demo's)."""
    from tvfdit.pretrain.run import run_pretrain

    command = command or f"tvfdit demo --weights sim --preset {preset}"
    return run_pretrain(sim_pretrain_config(preset), command=command, progress=progress, log=log)


def stage_policy_config(
    preset: str, weights: str, overrides: tuple[str, ...] = (), weights_folder: Path | None = None
) -> Any:
    """The policy config a stage trains: ``preset`` with the encoder ``weights`` and ``overrides``.
    With ``weights="sim"``, ``weights_folder`` is the folder :func:`pretrain_stage` made: its towers
    load from it and the preset's towers it does not hold stay random, named in
    ``encoder.random_towers`` (and so in the checkpoint and the reports). Without the folder yet, the
    config is checked at random weights."""
    from tvfdit.config import get_preset, preset_with_weights

    if weights != SIM_WEIGHTS:
        return preset_with_weights(preset, weights, overrides)
    if weights_folder is None:
        return preset_with_weights(preset, "random", overrides)
    held = {p.name for p in Path(weights_folder).iterdir() if p.is_dir()}
    random = [t for t in get_preset(preset).encoder.towers if t not in held]
    return preset_with_weights(
        preset, str(weights_folder), (*overrides, f"encoder.random_towers={json.dumps(random)}")
    )


def tower_weights(policy_cfg: Any) -> dict[str, list[str]]:
    """Which of ``policy_cfg``'s encoder towers load pretrained weights and which are random."""
    enc = policy_cfg.encoder
    random = [t for t in enc.towers if enc.tower_weights(t) == "random"]
    return {"pretrained": [t for t in enc.towers if t not in random], "random": random}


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
