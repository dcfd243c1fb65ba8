"""``tvfdit pretrain`` as a library call: frames, the objectives, the probes, the weights folder.

Stages, each resumable: render the training and held-out frame sets (shards that exist are kept),
train the ViT, probe random against pretrained weights on the held-out scenes, write the weights
folder with its manifest; then each further tower the config asks for (SigLIP2's pair, SmolLM2's
text tower), trained, probed and added to the same folder with its own record in the manifest.

The folder is keyed by the ViT's pretraining (:meth:`PretrainConfig.hash`): ``tiny``, ``tiny-demo``
and ``dinov3-smollm2-tiny`` share it, and each adds the towers it needs. A tower stage is done when
the manifest records it with its own config's hash (:meth:`PretrainConfig.stage_hash`); another
config of a tower trains it again in place. A folder whose ViT has another hash is replaced whole.
"""

from __future__ import annotations

import dataclasses
import math
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tvfdit.config import SMALL_PRESETS, ConfigError, DinoV3Config, PolicyConfig, get_preset
from tvfdit.pretrain.frames import CAMERAS, PRETRAIN_SEED_BASE, FrameSetConfig, seed_ranges
from tvfdit.pretrain.language import LanguagePretrainConfig
from tvfdit.pretrain.siglip import SiglipPretrainConfig
from tvfdit.pretrain.vision import VisionPretrainConfig
from tvfdit.pretrain.weights import (
    config_hash,
    default_root,
    git_commit,
    read_manifest,
    write_tower,
    write_weights,
)
from tvfdit.sim.names import TASKS

STAGE_TOWERS = ("dinov3", "siglip2", "smollm2", "smolvlm2")
_TOWER_PRESET = {
    "siglip2": "tiny",
    "smollm2": "dinov3-smollm2-tiny",
    "smolvlm2": "smolvlm2-tiny",
}  # who has the tower a preset lacks


@dataclass(frozen=True)
class PretrainConfig:
    """Pretrain the encoders of ``preset`` on about ``frames`` training frames.

    ``image_size``: the ViT's (and the frames'); None: the preset's. ``heldout_scenes``: scenes per
    task of the probe's held-out set. ``poses``: poses per scene (each drawn by every camera).
    ``towers``: the towers to build (of :data:`STAGE_TOWERS`; the ViT ``dinov3`` always, the folder's
    base); None: the preset's. A tower the preset lacks takes the architecture of the small preset
    that has it. ``vision``: the ViT's dense objective; ``smolvlm``: the same objective for SmolVLM2's
    vision tower (the same settings by default: the same budget).
    """

    preset: str = "tiny"
    frames: int = 2304
    heldout_scenes: int = 4
    poses: int = 8
    image_size: int | None = None
    tasks: tuple[str, ...] = TASKS
    vision: VisionPretrainConfig = field(default_factory=VisionPretrainConfig)
    siglip: SiglipPretrainConfig = field(default_factory=SiglipPretrainConfig)
    language: LanguagePretrainConfig = field(default_factory=LanguagePretrainConfig)
    smolvlm: VisionPretrainConfig = field(default_factory=VisionPretrainConfig)
    towers: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "tasks", tuple(self.tasks))
        if self.towers is not None:
            object.__setattr__(self, "towers", tuple(self.towers))
            unknown = [t for t in self.towers if t not in STAGE_TOWERS]
            if unknown:
                raise ConfigError(f"PretrainConfig.towers: {unknown} are not pretrained here; choose from "
                                  f"{list(STAGE_TOWERS)}")  # fmt: skip
        if self.preset not in SMALL_PRESETS:
            raise ConfigError(
                f"tvfdit pretrain --preset {self.preset}: only the shrunk presets {list(SMALL_PRESETS)} are "
                "pretrained here (the others have real pretrained weights)"
            )
        if self.frames < 1 or self.heldout_scenes < 1 or self.poses < 1:
            raise ConfigError("PretrainConfig: frames, heldout_scenes and poses must be >= 1")

    def policy(self) -> PolicyConfig:
        """The preset at this image size (the ViT's, the cameras' and SigLIP2's grid alike; SmolVLM2's
        tile stays: it upsamples the cameras' images)."""
        cfg = get_preset(self.preset)
        if self.image_size is None:
            return cfg
        enc = cfg.encoder
        dino = dataclasses.replace(enc.dinov3, image_size=self.image_size) if enc.dinov3 else None
        sig = dataclasses.replace(enc.siglip2, image_size=self.image_size) if enc.siglip2 else None
        return cfg.replace(
            image_size=(self.image_size, self.image_size),
            encoder=dataclasses.replace(enc, dinov3=dino, siglip2=sig),
        )

    def dino(self) -> DinoV3Config:
        """The ViT of the folder: the preset's (``tiny``'s for ``smolvlm2-tiny``, which has none) at
        this image size; the frames are rendered at its size."""
        d = get_preset(self.preset).encoder.dinov3 or get_preset("tiny").encoder.dinov3
        return d if self.image_size is None else dataclasses.replace(d, image_size=self.image_size)

    @property
    def stages(self) -> tuple[str, ...]:
        """The towers built after the ViT, in order."""
        want = self.towers if self.towers is not None else get_preset(self.preset).encoder.towers
        return tuple(t for t in STAGE_TOWERS[1:] if t in want)

    def tower(self, name: str):
        """The architecture config of tower ``name`` (``siglip2`` at the pretraining image size)."""
        cfg = getattr(get_preset(self.preset).encoder, name) or getattr(
            get_preset(_TOWER_PRESET[name]).encoder, name
        )
        if name == "siglip2":
            cfg = dataclasses.replace(cfg, image_size=self.dino().image_size)
        return cfg

    def stage_config(self, name: str) -> dict[str, Any]:
        """What tower ``name``'s weights depend on: its architecture, its training and its data."""
        train, held = self.frame_sets()
        frames = {"train": train.to_dict(), "heldout": held.to_dict()}
        if name == "siglip2":
            return {"siglip2": dataclasses.asdict(self.tower(name)), "training": self.siglip.to_dict(),
                    "frames": frames}  # fmt: skip
        if name == "smolvlm2":
            return {"smolvlm2": dataclasses.asdict(self.tower(name)), "training": self.smolvlm.to_dict(),
                    "frames": frames, "tasks": list(self.tasks)}  # fmt: skip
        return {"smollm2": dataclasses.asdict(self.tower(name)), "training": self.language.to_dict(),
                "tasks": list(self.tasks)}  # fmt: skip

    def stage_hash(self, name: str) -> str:
        return config_hash(self.stage_config(name))

    def frame_sets(self) -> tuple[FrameSetConfig, FrameSetConfig]:
        size = self.dino().image_size
        per_scene = len(self.tasks) * self.poses * len(CAMERAS)
        scenes = max(1, math.ceil(self.frames / per_scene))
        train = FrameSetConfig(image_size=size, scenes=scenes, poses=self.poses, tasks=self.tasks)
        held = dataclasses.replace(train, scenes=self.heldout_scenes, split="heldout")
        return train, held

    def to_dict(self) -> dict[str, Any]:
        train, held = self.frame_sets()
        return {
            "preset": self.preset,
            "dinov3": dataclasses.asdict(self.dino()),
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
    from tvfdit.pretrain.frames import load_frames, render_frames

    folder = weights_folder(cfg, out)
    done = read_manifest(folder)
    base_done = done is not None and done.get("config_hash") == cfg.hash() and (folder / "dinov3").is_dir()
    stages_done = (done or {}).get("stages", {})
    todo = [t for t in cfg.stages if not (base_done and stages_done.get(t, {}).get("config_hash") == cfg.stage_hash(t)
                                          and (folder / t).is_dir())]  # fmt: skip
    if base_done and not todo:
        log(f"pretrain: {folder} already holds these weights (config {cfg.hash()}; {list(cfg.stages)})")
        return folder
    t0 = time.perf_counter()
    train_set, held_set = cfg.frame_sets()
    frames: dict[str, dict] = {}
    render_s = 0.0
    if not base_done or {"siglip2", "smolvlm2"} & set(todo):
        roots = {fs.split: render_frames(fs, frames_root(fs, frames_dir), progress=progress)
                 for fs in (train_set, held_set)}  # fmt: skip
        render_s = round(time.perf_counter() - t0, 1)
        frames = {
            "train": load_frames(train_set, roots["train"]),
            "heldout": load_frames(held_set, roots["heldout"]),
        }
        log(
            f"pretrain: {len(frames['train']['rgb'])} training frames, {len(frames['heldout']['rgb'])} held-out frames"
        )
    if not base_done:
        _vision_stage(cfg, folder, frames, command, render_s, progress, log)
    for tower in todo:
        t1 = time.perf_counter()
        stage = {"siglip2": _siglip_stage, "smollm2": _language_stage, "smolvlm2": _smolvlm_stage}[tower]
        write, record = stage(cfg, frames, progress, log)
        record["wall_seconds"]["total"] = round(time.perf_counter() - t1, 1)
        record = {"command": command, "config_hash": cfg.stage_hash(tower), "config": cfg.stage_config(tower),
                  "commit": git_commit(), **record}  # fmt: skip
        write_tower(folder, tower, write, record)
        log(f"pretrain: {tower} in {folder / tower}")
    log(f"pretrain: weights in {folder} (load them with --weights {folder})")
    return folder


def _machine() -> dict[str, Any]:
    import torch

    return {"cpu": platform.processor() or platform.machine(), "torch_threads": torch.get_num_threads()}


def _vision_stage(cfg: PretrainConfig, folder: Path, frames: dict, command: str, render_s: float,
                  progress: bool, log) -> None:  # fmt: skip
    """Train and probe the ViT; write the weights folder (replacing an old one) with its manifest."""
    import torch

    from tvfdit.pretrain.probe import patch_tokens, probe, summary
    from tvfdit.pretrain.vision import build_trainable_vit, pretrain_vision
    from tvfdit.pretrain.weights import save_timm_vit

    train, held = frames["train"], frames["heldout"]
    train_set, _ = cfg.frame_sets()
    walls: dict[str, float] = {"render": render_s}
    dino = cfg.dino()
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
    walls["total"] = round(walls["render"] + walls["train"] + walls["probe"], 1)

    manifest = {
        "command": command,
        "config_hash": cfg.hash(),
        "config": cfg.to_dict(),
        "commit": git_commit(),
        "seed_ranges": seed_ranges(),
        "wall_seconds": walls,
        "machine": _machine(),
        "loss_history": history,
        "probe": figures,
        "note": "a stand-in trained here on the simulator's renders; not the real DINOv3",
        "stages": {},
    }
    write_weights(folder, {"dinov3": lambda d: save_timm_vit(model, d)}, manifest)


def _siglip_stage(cfg: PretrainConfig, frames: dict, progress: bool, log) -> tuple[Any, dict]:
    """Train the SigLIP2 pair, probe text-to-object retrieval on the held-out frames (random against
    trained); returns its writer and its manifest record."""
    from tvfdit.encoders.siglip2 import SIGLIP2_TEXT
    from tvfdit.encoders.tokenizer import HFTokenizer
    from tvfdit.pretrain.siglip import build_siglip_model, pretrain_siglip, retrieval_probe, save_siglip
    from tvfdit.pretrain.text import corpus, train_tokenizer

    sig = cfg.tower("siglip2")
    t1 = time.perf_counter()
    tok = train_tokenizer(corpus(cfg.tasks), cfg.siglip.vocab_size, "siglip")
    hf = HFTokenizer(tok, sig.text_length, SIGLIP2_TEXT)
    model, history = pretrain_siglip(
        sig, cfg.siglip, frames["train"], cfg.tasks, hf, progress=progress, log=log
    )
    train_s = round(time.perf_counter() - t1, 1)
    t2 = time.perf_counter()
    figures = {}
    for name, m in (("random", build_siglip_model(sig, tok, cfg.siglip.seed).eval()), ("pretrained", model)):
        figures[name] = retrieval_probe(m, hf, frames["heldout"], cfg.tasks)
        log(f"probe retrieval ({name}): objects {figures[name]['objects']} (chance {figures[name]['objects_chance']}), "
            f"tasks {figures[name]['tasks']} (chance {figures[name]['tasks_chance']})")  # fmt: skip
    record = {
        "wall_seconds": {"train": train_s, "probe": round(time.perf_counter() - t2, 1)},
        "machine": _machine(),
        "loss_history": history,
        "probe": figures,
        "note": "a stand-in trained here on the simulator's renders and our phrases; not the real SigLIP2",
    }
    return (lambda d: save_siglip(model, tok, d)), record


def _language_stage(cfg: PretrainConfig, frames: dict, progress: bool, log) -> tuple[Any, dict]:
    """Train SmolLM2's text tower on text alone, probe its held-out next-token loss (random against
    trained); returns its writer and its manifest record."""
    from tvfdit.pretrain.language import (
        build_language_model,
        heldout_loss,
        pretrain_language,
        save_language_model,
        split_texts,
    )
    from tvfdit.pretrain.text import corpus, train_tokenizer

    lm, lc = cfg.tower("smollm2"), cfg.language
    t1 = time.perf_counter()
    texts = corpus(cfg.tasks, range(PRETRAIN_SEED_BASE, PRETRAIN_SEED_BASE + lc.episode_seeds))
    train, held = split_texts(texts, lc.heldout_every)
    tok = train_tokenizer(train, lm.vocab_size, "smollm2")
    model, history = pretrain_language(lm, lc, train, tok, progress=progress, log=log)
    train_s = round(time.perf_counter() - t1, 1)
    t2 = time.perf_counter()
    rnd = build_language_model(lm, tok, lc.seed)
    figures = {
        "random": {"heldout_nats": heldout_loss(rnd, tok, held, lc.max_tokens)},
        "pretrained": {"heldout_nats": heldout_loss(model, tok, held, lc.max_tokens),
                       "train_nats": heldout_loss(model, tok, train, lc.max_tokens)},
        "texts": {"train": len(train), "heldout": len(held)},
    }  # fmt: skip
    log(f"probe next-token loss on held-out text: random {figures['random']['heldout_nats']}, "
        f"pretrained {figures['pretrained']['heldout_nats']} nats")  # fmt: skip
    record = {
        "wall_seconds": {"train": train_s, "probe": round(time.perf_counter() - t2, 1)},
        "machine": _machine(),
        "loss_history": history,
        "probe": figures,
        "note": "a stand-in trained here on our prompts and phrases (text alone); not the real SmolLM2",
    }
    return (lambda d: save_language_model(model, tok, d)), record


def _smolvlm_stage(cfg: PretrainConfig, frames: dict, progress: bool, log) -> tuple[Any, dict]:
    """Train SmolVLM2's vision tower with the dense objective, probe it as the ViT (random against
    trained, on the held-out frames' labels at its tile size); returns the whole model's writer and
    its manifest record."""
    from tvfdit.pretrain.probe import probe, summary
    from tvfdit.pretrain.smolvlm import (
        build_smolvlm,
        pretrain_smolvlm_vision,
        save_smolvlm,
        smolvlm_patch_tokens,
        tile_frames,
    )
    from tvfdit.pretrain.text import corpus

    vlm = cfg.tower("smolvlm2")
    texts = corpus(cfg.tasks)
    t0 = time.perf_counter()
    tiles = {k: tile_frames(vlm, f) for k, f in frames.items()}  # SmolVLM2's transform, once per frame
    tile_s = round(time.perf_counter() - t0, 1)
    t1 = time.perf_counter()
    model, tok, history = pretrain_smolvlm_vision(vlm, cfg.smolvlm, tiles["train"], texts, progress, log)
    train_s = round(time.perf_counter() - t1, 1)
    t2 = time.perf_counter()
    train_set, _ = cfg.frame_sets()
    figures = {}
    for name, m in (("random", build_smolvlm(vlm, cfg.smolvlm.seed, texts)[0].eval()), ("pretrained", model)):
        tr, he = (
            smolvlm_patch_tokens(m, tiles["train"]["rgb"]),
            smolvlm_patch_tokens(m, tiles["heldout"]["rgb"]),
        )
        res = probe(tiles["train"], tiles["heldout"], tr, he, train_set.tasks, train_set.cameras)
        figures[name] = {"mean": summary(res), "per_target": res}
        log(f"probe R^2 smolvlm2 vision ({name}): {summary(res)}")
    record = {
        "wall_seconds": {"tile": tile_s, "train": train_s, "probe": round(time.perf_counter() - t2, 1)},
        "machine": _machine(),
        "loss_history": history,
        "probe": figures,
        "pretrained_parts": ["model.vision_model"],
        "note": "SmolVLM2's loading path takes a whole model: its vision tower is pretrained here on the "
        "simulator's renders (the ViT's dense objective); the connector and the text decoder are at random "
        "weights (seed of the training config). A stand-in, not the real SmolVLM2",
    }
    return (lambda d: save_smolvlm(model, tok, d)), record
