"""``tvfdit eval``: closed-loop evaluation of a checkpoint in simulation."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="closed-loop rollouts in simulation: success rate, videos, plots, report")
    p.add_argument("--checkpoint", type=Path, required=True, help="policy checkpoint (save_pretrained)")
    p.add_argument("--task", default="transfer_cube", help="transfer_cube | insertion")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=100_000, help="episode i starts from seed + i")
    p.add_argument("--out", type=Path, default=None, help="report folder (default: runs/eval/<task>)")
    p.add_argument(
        "--prompt",
        default=None,
        help="task prompt (default: the checkpoint's training prompt if it was trained on one, "
        "else the task's concise prompt)",
    )
    p.add_argument("--query-every", type=int, default=1, help="ticks between inference requests")
    p.add_argument("--latency-ticks", type=int, default=0, help="simulated model latency in ticks")
    p.add_argument("--ensemble", choices=("temporal", "newest"), default="temporal")
    p.add_argument("--m", type=float, default=0.01, help="temporal ensembling exponent, w_i = exp(-m i)")
    p.add_argument(
        "--disturb-step", type=int, default=None, help="move the object at this step (paper Fig. 6)"
    )
    p.add_argument(
        "--disturb-offset", type=float, nargs=3, default=(0.05, 0.05, 0.0), metavar=("DX", "DY", "DZ")
    )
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
    p.add_argument("--device", default=None)
    p.add_argument("--dtype", default="auto", choices=("auto", "fp32", "bf16", "fp16"))
    p.add_argument("--json", action="store_true", help="print the report as one JSON object")
    p.set_defaults(func=run)


def checkpoint_meta(path: Path) -> dict:
    from tvfdit.eval.evaluate import checkpoint_config

    meta = checkpoint_config(path)
    return {
        "checkpoint": str(path),
        "preset": meta["policy"].get("name"),
        "encoder_weights": meta.get("encoder_weights"),
    }


def run(args: argparse.Namespace) -> int:
    from tvfdit.config import ConfigError
    from tvfdit.eval.evaluate import EvalConfig, default_prompt, evaluate, recorded_scene
    from tvfdit.eval.rollout import Disturbance, RolloutConfig
    from tvfdit.runtime.ensemble import EnsembleConfig
    from tvfdit.runtime.policy_io import load_inference
    from tvfdit.sim.aloha import parse_fovy

    infer = load_inference(args.checkpoint, device=args.device, seed=0, dtype=args.dtype)
    disturbance = (
        Disturbance(args.disturb_step, tuple(args.disturb_offset)) if args.disturb_step is not None else None
    )
    rcfg = RolloutConfig(
        prompt=args.prompt if args.prompt is not None else default_prompt(args.checkpoint, args.task),
        query_every=args.query_every,
        latency_ticks=args.latency_ticks,
        ensemble=EnsembleConfig(mode=args.ensemble, m=args.m),
        disturbance=disturbance,
    )
    out = args.out or Path("runs") / "eval" / args.task
    try:
        scene = recorded_scene(args.checkpoint)  # as the training data was drawn, unless told otherwise
        if args.fovy is not None:
            scene["fovy"] = parse_fovy(args.fovy)
        if args.visual_mesh_mm is not None:
            scene["visual_mesh_mm"] = args.visual_mesh_mm
        ecfg = EvalConfig(task=args.task, episodes=args.episodes, seed=args.seed, videos=args.videos, **scene)
    except ValueError as err:
        raise ConfigError(str(err)) from err
    report = evaluate(infer, infer.spec, rcfg, ecfg, out, meta=checkpoint_meta(args.checkpoint))
    if args.json:
        print(json.dumps(report))
    else:
        lo, hi = report["success_rate_wilson95"]
        print(f"{args.task}: success {report['successes']}/{report['episodes']} = {report['success_rate']:.0%} "
              f"(95% CI {lo:.0%}-{hi:.0%}); report: {out / 'report.md'}")  # fmt: skip
    return 0
