"""Evaluation: N rollouts on fixed seeds -> success rate with its 95% Wilson interval, reward stages,
videos, joint-trajectory and end-effector plots, ``report.json`` and ``report.md``."""

from __future__ import annotations

import dataclasses
import json
import time
from collections import Counter
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tvfdit.config import ConfigError
from tvfdit.eval.metrics import stage_distribution, wilson_interval
from tvfdit.eval.plots import plot_ee_paths, plot_joint_trajectories
from tvfdit.eval.rollout import EpisodeResult, InferFn, RolloutConfig, rollout
from tvfdit.runtime.spec import PolicySpec
from tvfdit.sim.meshes import VISUAL_MESH_MM, check_visual_mesh_mm


@dataclass(frozen=True)
class EvalConfig:
    task: str = "transfer_cube"
    episodes: int = 20
    seed: int = 100_000  # episode i uses seed + i; far from the recording seeds (0, 1, ...)
    videos: int = 2  # the first ``videos`` episodes are written as MP4
    fovy: tuple[tuple[str, float], ...] = ()  # (camera, degrees): as the training data was recorded
    visual_mesh_mm: float = VISUAL_MESH_MM  # the drawn meshes' grid (tvfdit.sim.meshes): as recorded
    # None: every episode uses the rollout's prompt; a variant (irrelevant / concise / detailed): each
    # episode uses the task's prompt of that variant for its seed (tube_arrangement_hole names the hole)
    prompt_variant: str | None = None

    def __post_init__(self) -> None:
        from tvfdit.sim.aloha import normalize_fovy
        from tvfdit.sim.prompts import VARIANTS

        if self.prompt_variant is not None and self.prompt_variant not in VARIANTS:
            raise ConfigError(
                f"EvalConfig.prompt_variant={self.prompt_variant!r}: use one of {list(VARIANTS)}"
            )

        object.__setattr__(self, "fovy", normalize_fovy(self.fovy))
        check_visual_mesh_mm(self.visual_mesh_mm, "EvalConfig.")
        if self.episodes < 1:
            raise ConfigError(f"EvalConfig.episodes={self.episodes} must be >= 1")
        if self.videos < 0:
            raise ConfigError(f"EvalConfig.videos={self.videos} must be >= 0")


def recorded_scene(checkpoint: str | Path) -> dict[str, Any]:
    """How a checkpoint's training data was drawn, as :class:`EvalConfig` / ``SimConfig`` fields, from
    one read of its ``config.json``: ``fovy`` (``()``: the scene's own, also for data that ``tvfdit sim
    record`` did not write) and ``visual_mesh_mm`` (the value ``tvfdit sim record`` stored; the default
    :data:`~tvfdit.sim.meshes.VISUAL_MESH_MM` for data it did not record)."""
    from tvfdit.models.checkpoint_meta import read_checkpoint_meta
    from tvfdit.sim.aloha import normalize_fovy

    recorded = read_checkpoint_meta(checkpoint).recorded_with
    return {
        "fovy": normalize_fovy(recorded.get("fovy") or ()),
        "visual_mesh_mm": float(recorded.get("visual_mesh_mm", VISUAL_MESH_MM)),
    }


def default_prompt(checkpoint: str | Path, task: str) -> str:
    """The prompt to evaluate a checkpoint with when none is given: the one it was trained on for
    this task (``trained_prompts`` in its ``config.json``: its only prompt, or the one of a
    multi-task policy's prompts that is one of this task's variants), else the task's concise prompt."""
    from tvfdit.models.checkpoint_meta import read_checkpoint_meta
    from tvfdit.sim import prompt_variants

    trained = read_checkpoint_meta(checkpoint).trained_prompts
    if len(trained) == 1:
        return trained[0]
    mine = [p for p in prompt_variants(task).values() if p in trained]
    return mine[0] if len(mine) == 1 else prompt_variants(task)["concise"]


def default_prompt_variant(checkpoint: str | Path, task: str, probe_seeds: int = 64) -> str | None:
    """For a task whose prompts name a per-episode choice: the variant whose per-seed prompts the
    checkpoint was trained on (those of other tasks, in a multi-task policy, aside; ``concise`` if
    none matches); ``None`` for every other task."""
    from tvfdit.models.checkpoint_meta import read_checkpoint_meta
    from tvfdit.sim.prompts import DEFAULT_VARIANT, VARIANTS, per_episode, prompt_variants

    if not per_episode(task):
        return None
    trained = set(read_checkpoint_meta(checkpoint).trained_prompts)
    per_variant = {v: {prompt_variants(task, s)[v] for s in range(probe_seeds)} for v in VARIANTS}
    hits = {v: len(trained & prompts) for v, prompts in per_variant.items()}
    best = max(VARIANTS, key=lambda v: hits[v])
    return best if hits[best] else DEFAULT_VARIANT


def episode_prompt(rollout_config: RolloutConfig, config: EvalConfig, seed: int) -> str:
    """The prompt of the episode of ``seed``: the rollout's, or the task's of ``config.prompt_variant``."""
    if config.prompt_variant is None:
        return rollout_config.prompt
    from tvfdit.sim.prompts import per_episode, prompt_variants

    return prompt_variants(config.task, seed if per_episode(config.task) else None)[config.prompt_variant]


def write_video(frames: list[np.ndarray], path: Path, fps: int = 50) -> Path:
    from tvfdit.data.video import VideoEncoding, VideoWriter

    h, w = frames[0].shape[:2]
    h2, w2 = h - h % 2, w - w % 2  # yuv420p needs even sizes
    writer = VideoWriter(path, fps, h2, w2, VideoEncoding())
    writer.write(np.stack([f[:h2, :w2] for f in frames]))
    writer.close()
    return path


def evaluate(
    infer: InferFn,
    spec: PolicySpec,
    rollout_config: RolloutConfig,
    config: EvalConfig,
    out: str | Path,
    meta: dict[str, Any] | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Run the episodes, write everything under ``out`` and return the report (also ``out/report.json``)."""
    out = Path(out)
    (out / "videos").mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    results, videos = run_episodes(infer, spec, rollout_config, config, out, progress)
    wall = time.perf_counter() - start
    plots = write_plots(results, out)
    report = {
        **(meta or {}),
        **build_report(results, rollout_config, config),
        "wall_seconds": wall,
        "videos": videos,
        "plots": plots,
    }
    (out / "report.json").write_text(json.dumps(report, indent=2))
    (out / "report.md").write_text(render_markdown(report))
    return report


def run_episodes(
    infer: InferFn,
    spec: PolicySpec,
    rollout_config: RolloutConfig,
    config: EvalConfig,
    out: Path,
    progress: bool = True,
) -> tuple[list[EpisodeResult], list[str]]:
    """The episodes' results (seeds ``config.seed + i``) and the videos written under ``out/videos``
    (paths relative to ``out``) of the first ``config.videos``."""
    from tqdm import tqdm

    from tvfdit.sim import make_sim

    results: list[EpisodeResult] = []
    videos: list[str] = []
    with make_sim(
        config.task,
        seed=config.seed,
        image_size=spec.image_size,
        cameras=spec.cameras,
        fovy=config.fovy,
        visual_mesh_mm=config.visual_mesh_mm,
    ) as sim:
        bar = tqdm(range(config.episodes), desc=f"eval {config.task}", unit="ep", disable=not progress)
        for i in bar:
            seed = config.seed + i
            episode_config = dataclasses.replace(
                rollout_config, prompt=episode_prompt(rollout_config, config, seed)
            )
            r = rollout(sim, infer, spec, episode_config, seed=seed, video=i < config.videos)
            results.append(r)
            if r.frames:
                name = f"videos/episode_{i:03d}_seed{r.seed}_{'success' if r.success else 'fail'}.mp4"
                videos.append(str(write_video(r.frames, out / name).relative_to(out)))
                r.frames = None
            bar.set_postfix(success=f"{sum(x.success for x in results)}/{len(results)}")
    return results, videos


def write_plots(results: list[EpisodeResult], out: Path) -> list[str]:
    """The joint-trajectory and end-effector plots under ``out`` (paths relative to it)."""
    ok = [r.success for r in results]
    return [
        str(
            plot_joint_trajectories(
                [r.qpos for r in results], out / "joint_trajectories.png", ok
            ).relative_to(out)
        ),
        str(plot_ee_paths([r.ee for r in results], out / "ee_paths.png", ok).relative_to(out)),
    ]


def build_report(
    results: list[EpisodeResult], rollout_config: RolloutConfig, config: EvalConfig
) -> dict[str, Any]:
    """The report's figures: success rate with its 95% Wilson interval, reward stages, the settings,
    the episodes."""
    from tvfdit.sim.scenes import task_spec

    stages = task_spec(config.task)
    successes = sum(r.success for r in results)
    lo, hi = wilson_interval(successes, len(results))
    histogram = stage_distribution([r.max_reward for r in results], stages.max_reward)
    metric_names = sorted({k for r in results for k in r.metrics})
    return {
        "task": config.task,
        "episodes": len(results),
        "seeds": [r.seed for r in results],
        "successes": successes,
        "success_rate": successes / len(results),
        "success_rate_wilson95": [lo, hi],
        "reward_stages": {str(k): v for k, v in histogram.items()},
        "smoothness": smoothness(results),
        "stage_names": {str(k): stages.stage_name(k) for k in histogram},
        "failure_causes": dict(Counter(r.failure for r in results if r.failure).most_common()),
        "task_metrics_mean": {
            k: float(np.mean([r.metrics[k] for r in results if k in r.metrics])) for k in metric_names
        },
        "prompt": rollout_config.prompt if config.prompt_variant is None else None,
        "prompt_variant": config.prompt_variant,
        "camera_fovy": dict(config.fovy),
        "visual_mesh_mm": config.visual_mesh_mm,
        "rollout": {
            "query_every": rollout_config.query_every,
            "latency_ticks": rollout_config.latency_ticks,
            "ensemble": asdict(rollout_config.ensemble),
            "disturbance": asdict(rollout_config.disturbance) if rollout_config.disturbance else None,
        },
        "per_episode": [r.summary() for r in results],
    }


def smoothness(results: list[EpisodeResult]) -> dict[str, float]:
    """The episodes' commanded motion: the seam jump (largest joint change at a chunk switch) as the
    mean over episodes and the largest, the mean jerk, and the shares of ticks the safety limits changed
    (either limit, and the rate limit alone: a clamp is mostly a gripper predicted beyond its range)."""
    seams = [r.seam_jump for r in results]
    ticks = max(sum(r.steps for r in results), 1)
    return {
        "seam_jump_mean": float(np.mean(seams)),
        "seam_jump_max": float(np.max(seams)),
        "jerk_mean": float(np.mean([r.jerk for r in results])),
        "safety_limited_share": sum(r.limited for r in results) / ticks,
        "rate_limited_share": sum(r.rate_limited for r in results) / ticks,
    }


def render_markdown(r: dict[str, Any]) -> str:
    lo, hi = r["success_rate_wilson95"]
    prompt = (
        f"`{r['prompt']}`"
        if r.get("prompt") is not None
        else f"the task's {r['prompt_variant']} prompt of each episode"
    )
    lines = [
        f"# Evaluation: {r['task']}",
        "",
        f"- success: **{r['successes']}/{r['episodes']} = {r['success_rate']:.0%}** (95% Wilson interval {lo:.0%} - {hi:.0%})",
        f"- prompt: {prompt}",
    ]
    if r.get("method") == "playback":
        pb = r["playback"]
        seed = f", recorded from seed {pb['seed']}" if pb.get("seed") is not None else ""
        lines[-1] += " (not used: the playback replays its actions open-loop)"
        lines.append(f"- method: playback of episode {pb['episode']} of `{pb['dataset']}`{seed}")
    for key in ("checkpoint", "encoder_weights", "preset"):
        if key in r:
            lines.append(f"- {key.replace('_', ' ')}: `{r[key]}`")
    ro = r["rollout"]
    lines.append(
        f"- a chunk every {ro['query_every']} tick(s), usable {ro['latency_ticks']} tick(s) later; "
        f"ensembling {ro['ensemble']['mode']} (m = {ro['ensemble']['m']})"
    )
    if ro["disturbance"]:
        from tvfdit.eval.rollout import Disturbance

        lines.append(f"- disturbance: {Disturbance(**ro['disturbance']).describe()}")
    for name, value in r.get("task_metrics_mean", {}).items():
        lines.append(f"- mean {name.replace('_', ' ')}: {value:.3g}")
    sm = r["smoothness"]
    lines.append(
        f"- commanded motion: seam jump {sm['seam_jump_mean']:.4f} mean / {sm['seam_jump_max']:.4f} max, "
        f"jerk {sm['jerk_mean']:.2e}, safety-limited {sm['safety_limited_share']:.1%} of the ticks "
        f"(rate-limited {sm['rate_limited_share']:.1%})"
    )
    names = r.get("stage_names", {})
    lines += ["", "| top reward stage | episodes |", "|---|---|"]
    lines += [f"| {k}: {names.get(k, '')} | {v} |" for k, v in r["reward_stages"].items()]
    if r.get("failure_causes"):
        lines += ["", "| failure cause | episodes |", "|---|---|"]
        lines += [f"| {cause} | {n} |" for cause, n in r["failure_causes"].items()]
    metrics = list(r.get("task_metrics_mean", {}))  # the task's own figures, a column each
    lines += [
        "",
        "| seed | success | top stage | steps | seam jump | jerk | failure |"
        + "".join(f" {m.replace('_', ' ')} |" for m in metrics),
        "|---|---|---|---|---|---|---|" + "---|" * len(metrics),
    ]
    lines += [
        f"| {e['seed']} | {'yes' if e['success'] else 'no'} | {e['max_reward']}: {e.get('stage', '')} | {e['steps']} "
        f"| {e['seam_jump']:.4f} | {e['jerk']:.2e} | {e.get('failure') or ''} |"
        + "".join(f" {_metric(e.get('metrics', {}).get(m))} |" for m in metrics)
        for e in r["per_episode"]
    ]
    lines += media_markdown(r["videos"])
    return "\n".join(lines) + "\n"


def _metric(value: float | None) -> str:
    """One task figure in a table cell: integers as they are, the rest to three digits."""
    if value is None:
        return ""
    return str(int(value)) if float(value).is_integer() else f"{value:.3g}"


def media_markdown(videos: list[str], folder: str = "") -> list[str]:
    """Markdown lines showing an evaluation's plots and linking its videos; ``folder``: the evaluation
    folder relative to the document (``""``: the document is in it)."""
    prefix = f"{folder}/" if folder else ""
    lines = [
        "",
        f"![joint trajectories]({prefix}joint_trajectories.png)",
        "",
        f"![end-effector paths]({prefix}ee_paths.png)",
        "",
    ]
    return lines + [f"- video: [{prefix}{v}]({prefix}{v})" for v in videos]
