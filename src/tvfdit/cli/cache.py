"""``tvfdit cache``: encode a dataset once with the frozen encoders (memory-mapped feature cache)."""

from __future__ import annotations

import argparse

from tvfdit.cli.cameras import add_camera_option
from tvfdit.cli.options import add_device_arg, add_prompt_variant, preset_help


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "cache",
        help="encode a dataset once with the frozen encoders (memory-mapped feature cache)",
        description="Encode every frame of every camera once with the policy's frozen encoders and store "
        "the float16 tokens (plus the prompts' text tokens) for fast training. Resumable: rerun after "
        "an interruption and only the missing units are computed.",
    )
    p.add_argument("--dataset", required=True, help="LeRobotDataset v3 directory or hub repo id")
    p.add_argument("--preset", default="paper", help=preset_help())
    p.add_argument(
        "--weights",
        default=None,
        metavar="random|pretrained|FOLDER",
        help="random | pretrained | a weights folder (tvfdit pretrain writes one); default: random for the small presets, pretrained otherwise",
    )
    p.add_argument(
        "--seed", type=int, default=0, help="seed of the policy build (random encoder weights come from it)"
    )
    p.add_argument(
        "--prompt", default=None, help="replace every task by this prompt (as tvfdit train --prompt)"
    )
    add_prompt_variant(p, "encode (as tvfdit train --prompt-variant)")
    p.add_argument(
        "--out", default=None, help="cache root (default: <dataset>.tvfdit-cache next to the dataset)"
    )
    p.add_argument("--batch-size", type=int, default=64, help="frames per encoder call")
    add_device_arg(p, "the encoders")
    add_camera_option(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import torch

    from tvfdit.cli.cameras import dataset_cameras, parse_cameras, with_cameras
    from tvfdit.cli.options import variant_prompts
    from tvfdit.config import default_weights, preset_with_weights
    from tvfdit.data.feature_cache import build_cache, default_cache_root
    from tvfdit.data.lerobot_v3 import LeRobotV3Dataset
    from tvfdit.data.windows import SampleConfig, TrainingSamples
    from tvfdit.hardware import resolve_device
    from tvfdit.models import TVFDiTPolicy

    weights = args.weights or default_weights(args.preset)
    mapping = parse_cameras(args.cameras)
    cfg = with_cameras(preset_with_weights(args.preset, weights), mapping)  # as tvfdit train --camera
    ds = LeRobotV3Dataset(args.dataset)
    prompt = variant_prompts(args, ds) if args.prompt_variant is not None else args.prompt
    sample_config = SampleConfig.from_policy(cfg, prompt=prompt, cameras=dataset_cameras(cfg, ds, mapping))
    samples = TrainingSamples(ds, sample_config, load_images=False)
    device = resolve_device(args.device)
    torch.manual_seed(args.seed)  # same seed -> same policy build as `tvfdit train --seed`
    policy = TVFDiTPolicy(cfg).to(device)
    root = args.out or default_cache_root(ds.root)
    cache = build_cache(samples, policy.encoders, cfg, root, batch_size=args.batch_size)
    print(f"feature cache ready: {cache.dir}")
    return 0
