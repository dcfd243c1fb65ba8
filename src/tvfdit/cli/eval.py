"""``tvfdit eval``: closed-loop evaluation of a checkpoint in simulation."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from typing import Any

from tvfdit.cli.cameras import VIDEO_PREFIX, add_camera_option, parse_cameras
from tvfdit.cli.options import DTYPES, add_device_arg, add_ensemble_args, add_guidance_arg
from tvfdit.sim.names import TASKS


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="closed-loop rollouts in simulation: success rate, videos, plots, report")
    p.add_argument("--checkpoint", type=Path, default=None, help="policy checkpoint (save_pretrained)")
    p.add_argument("--playback", type=Path, default=None, metavar="DATASET",
                   help="instead of a policy, replay episode --episode of this dataset's recorded actions "
                        "open-loop in every episode (the paper's playback baseline)")  # fmt: skip
    p.add_argument("--episode", type=int, default=None, metavar="K", help="the episode --playback replays")
    p.add_argument("--recorded-seed", action="store_true",
                   help="with --playback: episode i starts from the replayed episode's own seed + i "
                        "(a 'tvfdit sim record' dataset stores it), instead of --seed + i")  # fmt: skip
    p.add_argument("--task", default=None, choices=TASKS,
                   help="the sim task (default transfer_cube; with --playback the task the dataset was "
                        "recorded in)")  # fmt: skip
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=100_000, help="episode i starts from seed + i")
    p.add_argument("--out", type=Path, default=None, help="report folder (default: runs/eval/<task>)")
    p.add_argument(
        "--prompt",
        default=None,
        help="task prompt (default: the checkpoint's training prompt if it was trained on one, "
        "else the task's concise prompt)",
    )
    p.add_argument("--prompt-variant", default=None, choices=("irrelevant", "concise", "detailed"),
                   help="each episode's prompt is the task's prompt of this granularity for its seed "
                        "(default for tube_arrangement_hole, whose prompt names the target hole: the "
                        "variant the checkpoint was trained on)")  # fmt: skip
    p.add_argument("--max-steps", type=int, default=None, metavar="N",
                   help="end each episode after N ticks (default: the task's episode length)")  # fmt: skip
    p.add_argument("--query-every", type=int, default=1, help="ticks between inference requests")
    p.add_argument("--latency-ticks", type=int, default=0, help="simulated model latency in ticks")
    add_ensemble_args(p)
    add_guidance_arg(p)
    p.add_argument("--disturb-step", type=int, default=None,
                   help="disturb an object at this step (paper Fig. 6): move it (--disturb-offset) and/or "
                        "turn it (--disturb-rotate)")  # fmt: skip
    p.add_argument("--disturb-offset", type=float, nargs=3, default=None, metavar=("DX", "DY", "DZ"),
                   help="metres to move the object by (default 0.05 0.05 0, or none with --disturb-rotate)")  # fmt: skip
    p.add_argument("--disturb-rotate", type=float, default=0.0, metavar="DEG",
                   help="degrees to turn the object by: in the grip of the hand holding it (tube_cleaning: "
                        "the tube in the left hand), else about the vertical")  # fmt: skip
    p.add_argument("--disturb-object", default=None, metavar="JOINT",
                   help="the object's free joint (default: the task's first object)")  # fmt: skip
    p.add_argument("--videos", type=int, default=2, help="how many episodes to write as MP4")
    p.add_argument("--fovy", default=None, metavar="CAMERA=DEGREES[,...]",
                   help="cameras' fields of view (default: those the checkpoint's training data was "
                        "recorded with, else the scene's)")  # fmt: skip
    p.add_argument(
        "--visual-mesh-mm",
        type=float,
        default=None,
        metavar="MM",
        help="grid of the drawn meshes (default: as the checkpoint's training data was recorded)",
    )
    add_camera_option(
        p,
        "SCENE_CAMERA",
        text="render the policy's camera NAME from this scene camera "
        "(top, left_wrist, right_wrist, angle, ...) or recorded key (cam_high, cam_left_wrist, "
        "cam_right_wrist), repeatable; default: the scene camera of the policy camera's name",
    )
    add_device_arg(p)
    p.add_argument("--dtype", default="auto", choices=DTYPES)
    p.add_argument("--json", action="store_true", help="print the report as one JSON object")
    p.set_defaults(func=run)


def scene_cameras(spec: Any, items: list[str]) -> dict[str, str]:
    """Policy camera -> scene camera for ``--camera`` (a recorded dataset key names the scene camera
    ``tvfdit sim record`` stores under it); unmapped policy cameras render the scene camera of their name."""
    from tvfdit.config import ConfigError
    from tvfdit.sim.record import CAMERA_KEYS

    recorded = {key.removeprefix(VIDEO_PREFIX): cam for cam, key in CAMERA_KEYS.items()}
    mapping = parse_cameras(items)
    unknown = [name for name in mapping if name not in spec.cameras]
    if unknown:
        raise ConfigError(f"--camera {unknown[0]}=...: the policy has no camera {unknown[0]!r}; its cameras "
                          f"are {list(spec.cameras)}")  # fmt: skip
    out = {}
    for cam in spec.cameras:
        key = mapping.get(cam, cam)
        out[cam] = recorded.get(key.removeprefix(VIDEO_PREFIX), key)
    if len(set(out.values())) < len(out):
        raise ConfigError(f"--camera: two policy cameras would render the same scene camera ({out})")
    return out


def with_scene_cameras(infer: Any, spec: Any, scene: dict[str, str]) -> tuple[Any, Any]:
    """``(infer, spec)`` that render ``scene``'s cameras and hand them to the policy under its names."""
    if all(cam == sc for cam, sc in scene.items()):
        return infer, spec
    to_policy = {sc: cam for cam, sc in scene.items()}

    def renamed(model_input: dict[str, Any]) -> Any:
        images = {to_policy[k]: v for k, v in model_input["images"].items()}
        return infer({**model_input, "images": images})

    return renamed, dataclasses.replace(spec, cameras=tuple(scene.values()))


def run(args: argparse.Namespace) -> int:
    from tvfdit.config import ConfigError

    if (args.checkpoint is None) == (args.playback is None):
        raise ConfigError(
            "tvfdit eval needs --checkpoint C (a policy) or --playback DATASET --episode K, one of them"
        )
    if args.playback is not None:
        return run_playback(args)
    if args.episode is not None or args.recorded_seed:
        raise ConfigError("--episode / --recorded-seed belong to --playback DATASET; a checkpoint's "
                          "episodes start from --seed")  # fmt: skip
    return run_policy(args)


# options that steer a policy's rollouts: a playback, which reads no observation, refuses them
_POLICY_ONLY = {"prompt": None, "prompt_variant": None, "max_steps": None, "query_every": 1, "latency_ticks": 0,
                "ensemble": "temporal", "m": 0.01, "disturb_step": None, "disturb_offset": None,
                "disturb_rotate": 0.0, "disturb_object": None, "cameras": [], "device": "auto",
                "dtype": "auto"}  # fmt: skip


def run_playback(args: argparse.Namespace) -> int:
    from tvfdit.config import ConfigError
    from tvfdit.eval.evaluate import EvalConfig
    from tvfdit.eval.playback import load_recorded_episode, playback_episodes
    from tvfdit.sim.aloha import normalize_fovy, parse_fovy
    from tvfdit.sim.meshes import VISUAL_MESH_MM

    given = [k for k, default in _POLICY_ONLY.items() if getattr(args, k) != default]
    if given:
        flags = ", ".join("--" + ("camera" if k == "cameras" else k.replace("_", "-")) for k in given)
        raise ConfigError(f"{flags}: a playback replays recorded actions and runs no policy; drop them")
    if args.episode is None:
        raise ConfigError(f"--playback {args.playback} needs --episode K: which recorded episode to replay")
    recorded = load_recorded_episode(args.playback, args.episode)
    task = args.task or recorded.require_task()
    rec = recorded.record_config  # the scene as the demonstration was drawn, unless told otherwise
    try:
        ecfg = EvalConfig(
            task=task,
            episodes=args.episodes,
            seed=recorded.require_seed() if args.recorded_seed else args.seed,
            videos=args.videos,
            fovy=parse_fovy(args.fovy) if args.fovy is not None else normalize_fovy(rec.get("fovy") or ()),
            visual_mesh_mm=args.visual_mesh_mm
            if args.visual_mesh_mm is not None
            else float(rec.get("visual_mesh_mm", VISUAL_MESH_MM)),
        )
    except ValueError as err:
        raise ConfigError(str(err)) from err
    out = args.out or Path("runs") / "eval" / f"{task}_playback"
    report = playback_episodes(args.playback, args.episode, ecfg, out)
    return _print_report(args, task, report, out)


def _print_report(args: argparse.Namespace, task: str, report: dict[str, Any], out: Path) -> int:
    if args.json:
        print(json.dumps(report))
    else:
        lo, hi = report["success_rate_wilson95"]
        print(f"{task}: success {report['successes']}/{report['episodes']} = {report['success_rate']:.0%} "
              f"(95% CI {lo:.0%}-{hi:.0%}); report: {out / 'report.md'}")  # fmt: skip
    return 0


def run_policy(args: argparse.Namespace) -> int:
    from tvfdit.config import ConfigError
    from tvfdit.eval.evaluate import (
        EvalConfig,
        default_prompt,
        default_prompt_variant,
        evaluate,
        recorded_scene,
    )
    from tvfdit.eval.rollout import Disturbance, RolloutConfig
    from tvfdit.models.checkpoint_meta import read_checkpoint_meta
    from tvfdit.runtime.ensemble import EnsembleConfig
    from tvfdit.runtime.policy_io import load_inference
    from tvfdit.sim.aloha import parse_fovy

    task = args.task or "transfer_cube"
    infer = load_inference(
        args.checkpoint, device=args.device, seed=0, dtype=args.dtype, max_guidance=args.max_guidance
    )
    policy_fn, spec = with_scene_cameras(infer, infer.spec, scene_cameras(infer.spec, args.cameras))
    disturbance = None
    if args.disturb_step is not None:
        offset = args.disturb_offset or ((0.0, 0.0, 0.0) if args.disturb_rotate else (0.05, 0.05, 0.0))
        disturbance = Disturbance(args.disturb_step, tuple(offset), args.disturb_object, args.disturb_rotate)
    elif args.disturb_offset is not None or args.disturb_rotate or args.disturb_object is not None:
        raise ConfigError("--disturb-offset / --disturb-rotate / --disturb-object need --disturb-step N")
    variant = args.prompt_variant
    if variant is None and args.prompt is None:
        variant = default_prompt_variant(args.checkpoint, task)
    rcfg = RolloutConfig(
        prompt=args.prompt if args.prompt is not None else default_prompt(args.checkpoint, task),
        query_every=args.query_every,
        latency_ticks=args.latency_ticks,
        ensemble=EnsembleConfig(mode=args.ensemble, m=args.m),
        disturbance=disturbance,
        max_steps=args.max_steps,
    )
    out = args.out or Path("runs") / "eval" / task
    try:
        scene = recorded_scene(args.checkpoint)  # as the training data was drawn, unless told otherwise
        if args.fovy is not None:
            scene["fovy"] = parse_fovy(args.fovy)
        if args.visual_mesh_mm is not None:
            scene["visual_mesh_mm"] = args.visual_mesh_mm
        ecfg = EvalConfig(
            task=task,
            episodes=args.episodes,
            seed=args.seed,
            videos=args.videos,
            prompt_variant=variant,
            **scene,
        )
    except ValueError as err:
        raise ConfigError(str(err)) from err
    report = evaluate(policy_fn, spec, rcfg, ecfg, out, meta=read_checkpoint_meta(args.checkpoint).summary())
    return _print_report(args, task, report, out)
