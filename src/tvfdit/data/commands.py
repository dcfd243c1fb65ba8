"""CLI commands of the data room: ``tvfdit convert`` and ``tvfdit cache``."""

from __future__ import annotations

import argparse

from tvfdit.commands.cameras import add_camera_option


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "convert",
        help="import ALOHA/ACT HDF5 episodes into a LeRobotDataset v3",
        description="Convert ALOHA/ACT HDF5 episode files (or directories of them) into a LeRobotDataset v3.",
    )
    p.add_argument(
        "--hdf5", nargs="+", required=True, metavar="DIR_OR_FILE", help="episode files or directories"
    )
    p.add_argument("--out", required=True, help="output dataset directory")
    p.add_argument("--fps", type=int, default=50, help="frame rate of the recordings (default 50)")
    p.add_argument("--task", required=True, help="task instruction stored with every episode")
    p.add_argument("--robot-type", default="aloha", help="robot_type written to meta/info.json")
    p.add_argument("--crf", type=int, default=23, help="H.264 quality, lower is better (default 23)")
    p.add_argument("--gop", type=int, default=2, help="keyframe interval; small = fast random access")
    p.add_argument("--lossless", action="store_true", help="bit-exact RGB video (libx264rgb, crf 0; large)")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    p.set_defaults(func=_convert)
    register_cache(subparsers)


def _convert(args: argparse.Namespace) -> int:
    from tvfdit.data.hdf5 import convert_hdf5
    from tvfdit.data.lerobot_v3 import LeRobotV3Dataset
    from tvfdit.data.video import VideoEncoding

    encoding = VideoEncoding(crf=args.crf, gop=args.gop, lossless=args.lossless)
    out = convert_hdf5(
        args.hdf5, args.out, fps=args.fps, task=args.task, robot_type=args.robot_type,
        encoding=encoding, overwrite=args.overwrite,
    )  # fmt: skip
    ds = LeRobotV3Dataset(out)
    print(f"wrote {ds.num_episodes} episodes, {ds.num_frames} frames, cameras {ds.camera_keys} to {out}")
    return 0


def register_cache(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "cache",
        help="encode a dataset once with the frozen encoders (memory-mapped feature cache)",
        description="Encode every frame of every camera once with the policy's frozen encoders and store "
        "the float16 tokens (plus the prompts' text tokens) for fast training. Resumable: rerun after "
        "an interruption and only the missing units are computed.",
    )
    p.add_argument("--dataset", required=True, help="LeRobotDataset v3 directory or hub repo id")
    p.add_argument("--preset", default="paper", help="policy preset: paper | tiny | dinov3-smollm2")
    p.add_argument(
        "--weights",
        default=None,
        choices=("pretrained", "random"),
        help="encoder weights (default: random for tiny, pretrained otherwise; as tvfdit train)",
    )
    p.add_argument(
        "--seed", type=int, default=0, help="seed of the policy build (random encoder weights come from it)"
    )
    p.add_argument(
        "--prompt", default=None, help="replace every task by this prompt (as tvfdit train --prompt)"
    )
    p.add_argument(
        "--out", default=None, help="cache root (default: <dataset>.tvfdit-cache next to the dataset)"
    )
    p.add_argument("--batch-size", type=int, default=64, help="frames per encoder call")
    p.add_argument("--device", default=None, help="torch device (default: cuda if available, else cpu)")
    add_camera_option(p)
    p.set_defaults(func=_cache)


def _cache(args: argparse.Namespace) -> int:
    import torch

    from tvfdit.commands.cameras import dataset_cameras, parse_cameras, with_cameras
    from tvfdit.config import get_preset
    from tvfdit.data.feature_cache import build_cache, default_cache_root
    from tvfdit.data.lerobot_v3 import LeRobotV3Dataset
    from tvfdit.data.windows import SampleConfig, TrainingSamples
    from tvfdit.models import TVFDiTPolicy
    from tvfdit.train.commands import default_weights

    weights = args.weights or default_weights(args.preset)
    mapping = parse_cameras(args.cameras)
    cfg = with_cameras(get_preset(args.preset, weights=weights), mapping)  # as tvfdit train --camera
    ds = LeRobotV3Dataset(args.dataset)
    sample_config = SampleConfig.from_policy(
        cfg, prompt=args.prompt, cameras=dataset_cameras(cfg, ds, mapping)
    )
    samples = TrainingSamples(ds, sample_config, load_images=False)
    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    torch.manual_seed(args.seed)  # same seed -> same policy build as `tvfdit train --seed`
    policy = TVFDiTPolicy(cfg).to(device)
    root = args.out or default_cache_root(ds.root)
    cache = build_cache(samples, policy.encoders, cfg, root, batch_size=args.batch_size)
    print(f"feature cache ready: {cache.dir}")
    return 0
