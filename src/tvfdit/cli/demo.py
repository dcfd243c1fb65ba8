"""``tvfdit demo``: record -> cache -> train -> evaluate, offline, with a report."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from tvfdit.cli.options import add_policy_overrides
from tvfdit.sim.names import TASKS

# demo flag -> (policy field, type, what it is): each is a shorthand for --set field=value
_ALIASES: dict[str, tuple[str, type, str]] = {
    "--chunk-size": ("chunk_size", int, "actions per predicted chunk"),
    "--state-dim": ("state_dim", int, "state token over the measured joints (14 for ALOHA; 0 = none)"),
    "--patch-position": ("adapter.patch_position", bool, "fixed 2-D patch positions in the adapter"),
    "--readout-tokens": ("readout.tokens", int, "read-out tokens per camera (0 = none)"),
    "--action-patch": ("expert.action_patch", int, "consecutive actions per action-expert token"),
    "--frames": ("n_frames", int, "observation frames per camera"),
}


def _alias_overrides(args: argparse.Namespace) -> list[str]:
    out = []
    for flag, (key, _, _) in _ALIASES.items():
        value = getattr(args, flag[2:].replace("-", "_"))
        if value is None:
            continue
        if key == "readout.tokens" and value == 0:
            out.append("readout=null")
        else:
            out.append(f"{key}={json.dumps(value)}")
    return out


def register(sub: argparse._SubParsersAction) -> None:
    from tvfdit.demo import DemoConfig

    # the defaults, read without building a DemoConfig (its checks import the simulator: --help stays fast)
    d = argparse.Namespace(**{f.name: f.default for f in dataclasses.fields(DemoConfig)})
    p = sub.add_parser(
        "demo", help="record sim demonstrations, build the feature cache, train, evaluate, report"
    )
    p.add_argument("--out", type=Path, default=d.out)
    p.add_argument("--task", default=d.task, choices=TASKS, help=f"the sim task (default {d.task})")
    p.add_argument("--preset", default=d.preset, help="tiny-demo (CPU, default) | tiny | paper (GPU) | ...")
    p.add_argument(
        "--weights",
        default=None,
        metavar="random|pretrained|sim|FOLDER",
        help="random | pretrained | sim (encoders pretrained here on the simulator's renders, built as a "
        "resumable stage when missing: tvfdit pretrain's defaults) | a weights folder (tvfdit pretrain "
        "writes one); default: random for the small presets, pretrained otherwise",
    )
    p.add_argument("--episodes", type=int, default=d.episodes, help="demonstrations to record")
    p.add_argument("--steps", type=int, default=d.steps, help="training micro-batches")
    p.add_argument("--batch-size", type=int, default=d.batch_size)
    p.add_argument("--lr", type=float, default=d.lr)
    p.add_argument(
        "--prompt-variant", default=d.prompt_variant, choices=("irrelevant", "concise", "detailed")
    )
    p.add_argument("--eval-episodes", type=int, default=d.eval_episodes)
    p.add_argument("--eval-max-steps", type=int, default=None, help="cap on an evaluation episode's steps")
    p.add_argument(
        "--query-every", type=int, default=d.query_every, help="ticks between inference requests in eval"
    )
    p.add_argument("--videos", type=int, default=d.videos)
    p.add_argument("--seed", type=int, default=d.seed)
    add_policy_overrides(p)
    for flag, (key, tp, what) in _ALIASES.items():  # shorthands for --set KEY=VALUE
        kind = argparse.BooleanOptionalAction if tp is bool else None
        p.add_argument(flag, type=None if kind else tp, action=kind, default=None,
                       help=f"{what} (--set {key}=...; default: the preset's)")  # fmt: skip
    p.add_argument("--no-compile", action="store_true", help="train without torch.compile")
    p.add_argument("--approach-noise", type=float, default=d.approach_noise,
                   help="metres: the expert's first waypoint above the cube is off by up to this, then "
                        "it corrects (demonstrations of recovery)")  # fmt: skip
    p.add_argument("--fovy", default=",".join(f"{c}={v:g}" for c, v in d.fovy), metavar="CAMERA=DEGREES[,...]",
                   help="cameras' fields of view in the recording and the evaluation (default %(default)s; "
                        "'' for the scene's own)")  # fmt: skip
    p.add_argument("--record-workers", type=int, default=d.record_workers,
                   help="processes recording at once (0: one per CPU core, up to 4)")  # fmt: skip
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tvfdit.config import ConfigError, default_weights
    from tvfdit.demo import DemoConfig, run_demo
    from tvfdit.sim.aloha import parse_fovy

    weights = args.weights or default_weights(args.preset)
    try:
        fovy = parse_fovy(args.fovy)
    except ValueError as err:
        raise ConfigError(str(err)) from err
    cfg = DemoConfig(
        out=args.out, task=args.task, preset=args.preset, weights=weights, episodes=args.episodes, steps=args.steps,
        batch_size=args.batch_size, lr=args.lr, prompt_variant=args.prompt_variant, eval_episodes=args.eval_episodes,
        eval_max_steps=args.eval_max_steps, query_every=args.query_every, videos=args.videos, seed=args.seed,
        compile=not args.no_compile, record_workers=args.record_workers, approach_noise=args.approach_noise, fovy=fovy,
        policy_overrides=(*_alias_overrides(args), *args.policy_overrides),
    )  # fmt: skip
    report = run_demo(cfg, progress=not args.no_progress)
    e = report["evaluation"]
    print(f"tvfdit demo: {cfg.task} success {e['successes']}/{e['episodes']} in {report['wall_seconds'] / 60:.1f} min; "
          f"report {cfg.out / 'report.md'}")  # fmt: skip
    return 0
