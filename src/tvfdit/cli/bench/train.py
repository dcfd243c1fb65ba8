"""``tvfdit bench train``: training samples/s with online encoders vs. the frozen-feature cache
(:mod:`tvfdit.train.bench`)."""

from __future__ import annotations

import argparse
import json

from tvfdit.cli.options import add_device_arg, add_policy_overrides


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("train", help="training samples/s: online encoders vs. feature cache")
    p.add_argument("--preset", default="tiny", help="policy preset (tiny | paper | smolvlm2-tiny | ...)")
    p.add_argument("--dataset", default=None, help="use this dataset instead of a synthetic one")
    p.add_argument(
        "--batch-size",
        type=int,
        default=None,
        help="micro-batch (default: 8 for the tiny presets, 2 otherwise)",
    )
    p.add_argument("--warmup-steps", type=int, default=None, help="untimed steps first")
    p.add_argument("--steps", type=int, default=None, help="timed steps per mode")
    add_device_arg(p)
    p.add_argument("--weights", default="random", choices=("random", "pretrained"),
                   help="encoder weights (default random: the speed does not depend on their values)")  # fmt: skip
    p.add_argument("--compile", action="store_true", help="torch.compile the training step (both modes)")
    add_policy_overrides(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tvfdit.train.bench import bench

    r = bench(
        args.preset,
        args.dataset,
        args.batch_size,
        args.warmup_steps,
        args.steps,
        args.device,
        args.weights,
        args.compile,
        args.policy_overrides,
    )
    if args.json:
        print(json.dumps(r))
        return 0
    print(f"tvfdit bench train: preset {r['preset']}, {r['device']}, micro-batch {r['batch_size']}, "
          f"{r['timed_steps']} timed steps per mode (median, in alternating blocks)"
          f"{', compiled' if r['compile'] else ''}"
          f"{''.join(f', --set {o}' for o in r['overrides'])}")  # fmt: skip
    print(f"{'mode':<10}{'samples/s':>12}")
    print(f"{'online':<10}{r['online_samples_per_s']:>12.2f}")
    if r["speedup"] is None:
        print("no feature cache: this preset encodes images and prompt jointly (SmolVLM2), online only")
        return 0
    print(f"{'cached':<10}{r['cached_samples_per_s']:>12.2f}")
    print(f"speed-up with the feature cache: {r['speedup']:.1f}x "
          f"(cache build: {r['cache_build_s']:.1f} s, {r['cache_frames_per_s']:.0f} frames/s)")  # fmt: skip
    return 0
