"""``tvfdit explain``: the adapter's cross-attention from the prompt to the cameras, as heat maps.

For one frame of a recorded episode it writes a PNG per prompt token and one of the mean over the
prompt (each a row of the cameras' current images with the map over the patch grid), and
``explain.json``; with ``--video`` an MP4 of the mean map over the whole episode. The maps are the
last adapter block's (``--layer`` picks another), averaged over its heads
(:mod:`tvfdit.models.attention_maps`).
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path
from typing import Any

from tvfdit.cli.cameras import add_camera_option
from tvfdit.cli.options import add_device_arg


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("explain", help="adapter attention maps: where each prompt token looks in the cameras")
    p.add_argument("--checkpoint", type=Path, required=True, help="policy checkpoint (save_pretrained)")
    p.add_argument("--dataset", required=True, help="LeRobotDataset v3 directory the frame comes from")
    p.add_argument("--episode", type=int, default=0, metavar="K", help="episode of the dataset (default 0)")
    p.add_argument("--frame", type=int, default=0, metavar="T", help="frame of the episode (default 0)")
    p.add_argument(
        "--out", type=Path, default=None, help="output folder (default runs/explain/ep<K>_frame<T>)"
    )
    p.add_argument("--prompt", default=None,
                   help="the prompt (default: the checkpoint's training prompt if it was trained on one, "
                        "else the frame's task)")  # fmt: skip
    p.add_argument(
        "--layer", type=int, default=-1, help="adapter block whose maps to draw (default -1: the last)"
    )
    p.add_argument("--video", action="store_true", help="also write an MP4 of the mean map over the episode")
    p.add_argument("--video-stride", type=int, default=1, metavar="N", help="every N-th frame in the video")
    add_camera_option(p)
    add_device_arg(p)
    p.set_defaults(func=run)


def _slug(token: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "", token)[:16] or "sym"


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from tvfdit.cli.cameras import dataset_cameras, parse_cameras
    from tvfdit.config import ConfigError
    from tvfdit.data.lerobot_v3 import LeRobotV3Dataset
    from tvfdit.data.windows import SampleConfig, TrainingSamples
    from tvfdit.eval.attention_plots import plot_attention_row
    from tvfdit.hardware import resolve_device
    from tvfdit.models import TVFDiTPolicy
    from tvfdit.models.attention_maps import adapter_attention

    policy = TVFDiTPolicy.from_pretrained(args.checkpoint, device=resolve_device(args.device))
    cfg = policy.config
    dataset = LeRobotV3Dataset(args.dataset)
    cameras = dataset_cameras(cfg, dataset, parse_cameras(args.cameras))
    samples = TrainingSamples(
        dataset, SampleConfig.from_policy(cfg, cameras=tuple(cameras.items())), episodes=[args.episode]
    )
    length = dataset.episode(args.episode).length
    if not 0 <= args.frame < length:
        raise ConfigError(f"--frame {args.frame}: episode {args.episode} has frames 0..{length - 1}")
    if not -cfg.adapter.layers <= args.layer < cfg.adapter.layers:
        raise ConfigError(f"--layer {args.layer}: the adapter has {cfg.adapter.layers} blocks (0..{cfg.adapter.layers - 1}, or -1)")  # fmt: skip
    trained = policy.trained_prompts
    prompt = args.prompt or (trained[0] if len(trained) == 1 else samples.prompt(args.episode, args.frame))
    out = args.out or Path("runs") / "explain" / f"ep{args.episode}_frame{args.frame}"

    def maps_at(frame: int) -> tuple[Any, list[np.ndarray]]:
        images = samples.images(args.episode, frame)  # {camera: uint8 (T, 3, H, W)}
        obs = {"images": {c: x[None].to(policy.device) for c, x in images.items()}, "prompt": [prompt]}
        now = [images[c][-1].permute(1, 2, 0).numpy() for c in cfg.cameras]  # the current frames (H, W, 3)
        return adapter_attention(policy, obs), now

    maps, now = maps_at(args.frame)
    g, layer = maps.grid, args.layer % cfg.adapter.layers
    per_token = maps.head_mean(layer)[0].float().cpu().numpy()  # (L, T, C, P)
    rows = [("mean", "the prompt's mean", maps.prompt_mean(layer)[0].float().cpu().numpy())]
    real = maps.mask[0].cpu().numpy()
    rows += [
        (f"token_{i:02d}_{_slug(tok)}", f"token {i} {tok!r}", per_token[i])
        for i, tok in enumerate(maps.tokens)
        if real[i]
    ]
    files = []
    for name, what, m in rows:  # m (T, C, P): the map over every frame; drawn: the current one
        current = m[-1].reshape(len(cfg.cameras), g, g)  # (C, g, g)
        shares = [float(s) for s in m[-1].sum(-1) / m.sum()]
        title = f"{what}: adapter block {layer}, mean of {maps.probs.shape[2]} heads; prompt {prompt!r}"
        files.append(str(plot_attention_row(now, current, cfg.cameras, shares, out / f"{name}.png", title).relative_to(out)))  # fmt: skip
    summary: dict[str, Any] = {
        "checkpoint": str(args.checkpoint), "dataset": str(args.dataset), "episode": args.episode,
        "frame": args.frame, "prompt": prompt, "layer": layer, "heads": int(maps.probs.shape[2]),
        "grid": [g, g], "cameras": list(cfg.cameras), "tokens": maps.tokens, "real_tokens": real.tolist(),
        "pngs": files,
    }  # fmt: skip
    if args.video:
        summary["video"] = _video(args, samples, length, maps_at, layer, out)
    (out / "explain.json").write_text(json.dumps(summary, indent=2))
    print(f"attention maps of {int(real.sum())} prompt tokens and their mean: {out}")
    return 0


def _video(args: argparse.Namespace, samples: Any, length: int, maps_at: Any, layer: int, out: Path) -> str:
    """An MP4 of the prompt's mean map over the episode's frames (every ``--video-stride``-th)."""
    from tqdm import tqdm

    from tvfdit.eval.attention_plots import overlay_row
    from tvfdit.eval.evaluate import write_video

    if args.video_stride < 1:
        from tvfdit.config import ConfigError

        raise ConfigError(f"--video-stride {args.video_stride} must be >= 1")
    frames = []
    for t in tqdm(range(0, length, args.video_stride), desc="attention video", unit="frame"):
        maps, now = maps_at(t)
        m = maps.prompt_mean(layer)[0, -1].float().cpu().numpy()  # (C, P): the current frame's
        frames.append(overlay_row(now, m.reshape(len(now), maps.grid, maps.grid)))
    fps = max(1, round(samples.dataset.fps / args.video_stride))
    name = f"episode_{args.episode:03d}_attention.mp4"
    return str(write_video(frames, out / name, fps=fps).relative_to(out))
