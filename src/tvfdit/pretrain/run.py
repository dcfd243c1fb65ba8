"""``tvfdit pretrain`` as a library call: frames, the vision objective, the probes, the weights folder.

Stages, each resumable: render the training and held-out frame sets (shards that exist are kept),
train the ViT, probe random against pretrained weights on the held-out scenes, write the weights
folder with its manifest. A folder whose manifest has this config's hash is left as it is.
"""

from __future__ import annotations

import dataclasses
import math
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tvfdit.config import SMALL_PRESETS, ConfigError, PolicyConfig, get_preset
from tvfdit.pretrain.frames import CAMERAS, FrameSetConfig, seed_ranges
from tvfdit.pretrain.vision import VisionPretrainConfig
from tvfdit.pretrain.weights import config_hash, default_root, git_commit, read_manifest, write_weights
from tvfdit.sim.names import TASKS


@dataclass(frozen=True)
class PretrainConfig:
    """Pretrain the vision encoder of ``preset`` on about ``frames`` training frames.

    ``image_size``: the ViT's (and the frames'); None: the preset's. ``heldout_scenes``: scenes per
    task of the probe's held-out set. ``poses``: poses per scene (each drawn by every camera).
    """

    preset: str = "tiny"
    frames: int = 2304
    heldout_scenes: int = 4
    poses: int = 8
    image_size: int | None = None
    tasks: tuple[str, ...] = TASKS
    vision: VisionPretrainConfig = field(default_factory=VisionPretrainConfig)

    def __post_init__(self) -> None:
        object.__setattr__(self, "tasks", tuple(self.tasks))
        if self.preset not in SMALL_PRESETS:
            raise ConfigError(
                f"tvfdit pretrain --preset {self.preset}: only the shrunk presets {list(SMALL_PRESETS)} are "
                "pretrained here (the others have real pretrained weights)"
            )
        if get_preset(self.preset).encoder.dinov3 is None:
            raise ConfigError(
                f"tvfdit pretrain --preset {self.preset}: its vision tower is SmolVLM2's; pretraining it is "
                "not built yet (choose tiny, tiny-demo or dinov3-smollm2-tiny)"
            )
        if self.frames < 1 or self.heldout_scenes < 1 or self.poses < 1:
            raise ConfigError("PretrainConfig: frames, heldout_scenes and poses must be >= 1")

    def policy(self) -> PolicyConfig:
        """The preset at this image size (the ViT's, the cameras' and SigLIP2's grid alike)."""
        cfg = get_preset(self.preset)
        if self.image_size is None:
            return cfg
        enc = cfg.encoder
        dino = dataclasses.replace(enc.dinov3, image_size=self.image_size)
        sig = dataclasses.replace(enc.siglip2, image_size=self.image_size) if enc.siglip2 else None
        return cfg.replace(
            image_size=(self.image_size, self.image_size),
            encoder=dataclasses.replace(enc, dinov3=dino, siglip2=sig),
        )

    def frame_sets(self) -> tuple[FrameSetConfig, FrameSetConfig]:
        size = self.policy().encoder.dinov3.image_size
        per_scene = len(self.tasks) * self.poses * len(CAMERAS)
        scenes = max(1, math.ceil(self.frames / per_scene))
        train = FrameSetConfig(image_size=size, scenes=scenes, poses=self.poses, tasks=self.tasks)
        held = dataclasses.replace(train, scenes=self.heldout_scenes, split="heldout")
        return train, held

    def to_dict(self) -> dict[str, Any]:
        train, held = self.frame_sets()
        return {
            "preset": self.preset,
            "dinov3": dataclasses.asdict(self.policy().encoder.dinov3),
            "frames": {"train": train.to_dict(), "heldout": held.to_dict()},
            "vision": self.vision.to_dict(),
        }

    def hash(self) -> str:
        """Keyed by what the weights depend on: the ViT, the frames and the training (not the preset's
        name: ``tiny``, ``tiny-demo`` and ``dinov3-smollm2-tiny`` share one ViT and so one set)."""
        return config_hash({k: v for k, v in self.to_dict().items() if k != "preset"})


def weights_folder(cfg: PretrainConfig, out: str | Path | None) -> Path:
    return Path(out).expanduser() if out is not None else default_root() / cfg.hash()


def frames_root(cfg: FrameSetConfig, frames_dir: str | Path | None) -> Path:
    base = (
        Path(frames_dir).expanduser() if frames_dir is not None else default_root().parent / "pretrain-frames"
    )
    return base / f"{cfg.split}-{config_hash(cfg.to_dict())}"


def run_pretrain(cfg: PretrainConfig, out: str | Path | None = None, frames_dir: str | Path | None = None,
                 command: str = "", progress: bool = True, log=print) -> Path:  # fmt: skip
    """Run every stage that is not done; returns the weights folder."""
    import torch

    from tvfdit.pretrain.frames import load_frames, render_frames
    from tvfdit.pretrain.probe import patch_tokens, probe, summary
    from tvfdit.pretrain.vision import build_trainable_vit, pretrain_vision
    from tvfdit.pretrain.weights import save_timm_vit

    folder = weights_folder(cfg, out)
    done = read_manifest(folder)
    if done is not None and done.get("config_hash") == cfg.hash():
        log(f"pretrain: {folder} already holds these weights (config {cfg.hash()})")
        return folder
    walls: dict[str, float] = {}
    t0 = time.perf_counter()
    train_set, held_set = cfg.frame_sets()
    roots = {}
    for fs in (train_set, held_set):
        roots[fs.split] = render_frames(fs, frames_root(fs, frames_dir), progress=progress)
    walls["render"] = round(time.perf_counter() - t0, 1)
    train, held = load_frames(train_set, roots["train"]), load_frames(held_set, roots["heldout"])
    log(f"pretrain: {len(train['rgb'])} training frames, {len(held['rgb'])} held-out frames")

    dino = cfg.policy().encoder.dinov3
    t1 = time.perf_counter()
    model, history = pretrain_vision(dino, cfg.vision, train, progress=progress, log=log)
    walls["train"] = round(time.perf_counter() - t1, 1)

    t2 = time.perf_counter()
    random_model, transform = build_trainable_vit(dino, cfg.vision.seed)  # the untrained start
    random_model.eval()
    figures = {}
    for name, m in (("random", random_model), ("pretrained", model)):
        with torch.no_grad():
            tr, he = patch_tokens(m, transform, train["rgb"]), patch_tokens(m, transform, held["rgb"])
        res = probe(train, held, tr, he, train_set.tasks, train_set.cameras)
        figures[name] = {"mean": summary(res), "per_target": res}
        log(f"probe R^2 ({name}): {summary(res)}")
    walls["probe"] = round(time.perf_counter() - t2, 1)
    walls["total"] = round(time.perf_counter() - t0, 1)

    manifest = {
        "command": command,
        "config_hash": cfg.hash(),
        "config": cfg.to_dict(),
        "commit": git_commit(),
        "seed_ranges": seed_ranges(),
        "wall_seconds": walls,
        "machine": {
            "cpu": platform.processor() or platform.machine(),
            "torch_threads": torch.get_num_threads(),
        },
        "loss_history": history,
        "probe": figures,
        "note": "a stand-in trained here on the simulator's renders; not the real DINOv3",
    }
    write_weights(folder, {"dinov3": lambda d: save_timm_vit(model, d)}, manifest)
    log(f"pretrain: weights in {folder} (load them with --weights {folder})")
    return folder
