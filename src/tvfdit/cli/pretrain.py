"""``tvfdit pretrain``: pretrain a small preset's encoders offline on the simulator's renders and our
text (:mod:`tvfdit.pretrain`), and write them where ``--weights FOLDER`` loads them.

Heavy imports (torch, MuJoCo) happen inside the command function.
"""

from __future__ import annotations

import argparse
import json
import shlex


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "pretrain",
        help="pretrain a small preset's encoders on simulator renders (segmentation + depth) and text",
        description="Render frames of every task's scenes (all cameras, arms along and near the scripted "
        "experts' paths) with their segmentation and depth, train the preset's DINOv3-shaped ViT to "
        "predict them per sub-patch, probe random against pretrained tokens on held-out scenes, and "
        "write the weights in timm's format with a manifest. Then the preset's other towers, into the same "
        "folder: SigLIP2's pair with SigLIP's sigmoid loss on frames with the task prompts and regions "
        "with phrases naming them (a transformers SiglipModel folder), SmolLM2's text tower on text alone "
        "(a LlamaForCausalLM folder), SmolVLM2's vision tower with the ViT's objective (the whole "
        "SmolVLMForConditionalGeneration folder, the rest random). Every stage resumes.",
    )
    p.add_argument("--preset", default="tiny", help="tiny | tiny-demo | dinov3-smollm2-tiny | smolvlm2-tiny (default tiny)")
    p.add_argument("--out", default=None,
                   help="weights folder (default ~/.cache/tvfdit/pretrained/<config hash>/)")  # fmt: skip
    p.add_argument("--frames-dir", default=None,
                   help="where the rendered frame sets go (default ~/.cache/tvfdit/pretrain-frames/)")  # fmt: skip
    p.add_argument("--frames", type=int, default=2304, help="training frames, about (default 2304)")
    p.add_argument("--heldout-scenes", type=int, default=4, help="held-out scenes per task for the probe")
    p.add_argument("--poses", type=int, default=8, help="arm poses per scene (default 8)")
    p.add_argument("--steps", type=int, default=600, help="the ViT's training steps (default 600)")
    p.add_argument("--towers", default=None,
                   help="comma-separated towers to build, of dinov3,siglip2,smollm2,smolvlm2 or 'all' (default: "
                   "the preset's; the ViT dinov3 always)")  # fmt: skip
    p.add_argument("--siglip-steps", type=int, default=300, help="SigLIP2 pair's training steps (default 300)")
    p.add_argument("--vlm-steps", type=int, default=None,
                   help="SmolVLM2 vision tower's training steps (default: --steps, the ViT's budget)")  # fmt: skip
    p.add_argument("--lm-steps", type=int, default=150, help="SmolLM2 text tower's training steps (default 150)")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument(
        "--image-size", type=int, default=None, help="ViT and frame size, px (default: the preset's)"
    )
    p.add_argument("--seed", type=int, default=0, help="initial weights, batches and augmentation")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import dataclasses
    from pathlib import Path

    from tvfdit.pretrain.language import LanguagePretrainConfig
    from tvfdit.pretrain.run import STAGE_TOWERS, PretrainConfig, run_pretrain
    from tvfdit.pretrain.siglip import SiglipPretrainConfig
    from tvfdit.pretrain.vision import VisionPretrainConfig

    vision = VisionPretrainConfig(steps=args.steps, batch_size=args.batch_size, lr=args.lr, seed=args.seed)
    towers = None
    if args.towers is not None:
        towers = STAGE_TOWERS if args.towers == "all" else tuple(t.strip() for t in args.towers.split(","))
    cfg = PretrainConfig(
        preset=args.preset, frames=args.frames, heldout_scenes=args.heldout_scenes, poses=args.poses,
        image_size=args.image_size, vision=vision, towers=towers,
        siglip=SiglipPretrainConfig(steps=args.siglip_steps, seed=args.seed),
        language=LanguagePretrainConfig(steps=args.lm_steps, seed=args.seed),
        smolvlm=dataclasses.replace(vision, steps=args.vlm_steps or args.steps),
    )  # fmt: skip
    folder = run_pretrain(
        cfg, args.out, args.frames_dir, command=command_line(args), progress=not args.no_progress
    )
    towers = [t for t in cfg.policy().encoder.towers if not (Path(folder) / t).is_dir()]
    keep = f" --set encoder.random_towers='{json.dumps(towers)}'" if towers else ""
    print(f"use them: --weights {folder}{keep}")
    return 0


def command_line(args: argparse.Namespace) -> str:
    """The command as given, every option spelled out (for the manifest)."""
    words = ["tvfdit", "pretrain"]
    for key in ("preset", "out", "frames_dir", "frames", "heldout_scenes", "poses", "steps", "towers",
                "siglip_steps", "vlm_steps", "lm_steps", "batch_size", "lr", "image_size", "seed"):  # fmt: skip
        value = getattr(args, key)
        if value is not None:
            words += [f"--{key.replace('_', '-')}", str(value)]
    return shlex.join(words)
