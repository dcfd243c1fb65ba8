"""Frozen vision-language encoders: DINOv3, SigLIP2, and the baselines SmolLM2 / SmolVLM2."""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from tvfdit.config import EncoderConfig
from tvfdit.encoders.dinov3 import DinoV3Encoder
from tvfdit.encoders.frozen import FrozenModule
from tvfdit.encoders.hub import PretrainedWeightsError, resolve_pretrained
from tvfdit.encoders.preprocess import PREPROCESSING_VERSION, write_processor_config
from tvfdit.encoders.siglip2 import (
    Siglip2TextEncoder,
    Siglip2VisionEncoder,
    build_siglip2,
    quiet_transformers,
)
from tvfdit.encoders.smollm2 import SmolLM2TextEncoder
from tvfdit.encoders.smolvlm2 import SmolVLM2Encoder
from tvfdit.encoders.tokenizer import ByteTokenizer, HFTokenizer

__all__ = [
    "ByteTokenizer",
    "DinoV3Encoder",
    "HFTokenizer",
    "PretrainedWeightsError",
    "Siglip2TextEncoder",
    "Siglip2VisionEncoder",
    "SmolLM2TextEncoder",
    "SmolVLM2Encoder",
    "VisionLanguageEncoders",
    "resolve_pretrained",
]


class VisionLanguageEncoders(FrozenModule):
    """All frozen encoders of a policy, built from an :class:`EncoderConfig`.

    TVF-DiT / baseline (ii): :meth:`encode_images` (per image, DINOv3 and SigLIP2 patch tokens
    concatenated per patch) and :meth:`encode_text`. Baseline (i): :meth:`encode_joint` (SmolVLM2).
    ``saved`` is the ``encoders/`` folder of a policy checkpoint: the architecture and tokenizers come
    from there and the weights from the checkpoint (no download). ``with_text=False`` builds no text
    tower (a deployment checkpoint brings its prompts' features instead).
    """

    def __init__(self, cfg: EncoderConfig, saved: Path | None = None, with_text: bool = True) -> None:
        super().__init__()
        self.cfg = cfg
        w = cfg.tower_weights  # per tower: random if cfg.random_towers names it, else cfg.weights
        sub = (lambda name: saved / name) if saved is not None else (lambda name: None)
        # timm: model name + kwargs fix the architecture, so a saved policy needs no extra files for it
        dino_weights = "random" if saved is not None else w("dinov3")
        self.dinov3 = DinoV3Encoder(cfg.dinov3, dino_weights) if cfg.dinov3 is not None else None
        self.siglip2_vision, self.siglip2_text = (None, None)
        if cfg.siglip2 is not None:
            self.siglip2_vision, self.siglip2_text = build_siglip2(
                cfg.siglip2, w("siglip2"), sub("siglip2"), with_text
            )
        use_smollm2 = cfg.smollm2 is not None and with_text
        self.smollm2 = SmolLM2TextEncoder(cfg.smollm2, w("smollm2"), sub("smollm2")) if use_smollm2 else None
        self.smolvlm2 = (
            SmolVLM2Encoder(cfg.smolvlm2, w("smolvlm2"), sub("smolvlm2"))
            if cfg.smolvlm2 is not None
            else None
        )

        towers = self.vision_towers
        self.vision_dim = sum(t.out_dim for t in towers)
        self.num_patches = towers[0].num_patches if towers else 0
        if any(t.num_patches != self.num_patches for t in towers):
            raise ValueError(
                f"vision towers disagree on patches per image: {[t.num_patches for t in towers]}"
            )
        text = self.text_tower
        self.text_dim = text.out_dim if text is not None else 0
        self.text_length = text.length if text is not None else 0
        if text is None and not with_text:  # the adapter still needs the absent tower's width
            if cfg.siglip2 is not None and cfg.siglip2.use_text and self.siglip2_vision is not None:
                self.text_dim = int(self.siglip2_vision.hf_config.text_config.hidden_size)
            elif cfg.smollm2 is not None:
                self.text_dim = _saved_width(sub("smollm2"), cfg.smollm2.width)
            self.text_length = cfg.text_length
        self.freeze()

    @property
    def vision_towers(self) -> list[nn.Module]:
        return [t for t in (self.dinov3, self.siglip2_vision) if t is not None]

    @property
    def text_tower(self) -> nn.Module | None:
        return self.siglip2_text if self.siglip2_text is not None else self.smollm2

    @torch.no_grad()
    def encode_images(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 (N, 3, H, W) -> (N, P, Dv) with Dv = 384 + 768 for TVF-DiT (in the encoders' dtype).

        Each tower gets the pixels its own reference transform makes (DINOv3: timm's; SigLIP2: its
        image processor's), on the encoders' device."""
        images = images.to(self.device)
        pixels: dict[object, torch.Tensor] = {}
        feats = []
        for tower in self.vision_towers:
            if tower.transform not in pixels:  # towers with the same transform share its output
                pixels[tower.transform] = tower.transform(images)
            feats.append(tower(pixels[tower.transform]))
        return torch.cat(feats, dim=-1)  # (N, P, Dv)

    def preprocessing_signature(self) -> dict[str, object]:
        """What the encoders' input functions are (image transforms, text conventions and a hash of
        the token ids of probe prompts), for the feature cache's fingerprint: a change to how images
        or prompts are prepared changes the fingerprint, so a cache of the old inputs is never read."""
        towers = {"dinov3": self.dinov3, "siglip2_vision": self.siglip2_vision, "smolvlm2": self.smolvlm2}
        text = self.text_tower
        return {
            "version": PREPROCESSING_VERSION,
            "images": {n: t.transform.signature() for n, t in towers.items() if t is not None},
            "text": text.tokenizer.signature() if text is not None else None,
        }

    @torch.no_grad()
    def encode_text(self, prompts: list[str]) -> torch.Tensor:
        """B prompts -> (B, L, Dt)."""
        if self.text_tower is None:
            raise RuntimeError("these encoders were built without a text tower (deployment checkpoint)")
        return self.text_tower(list(prompts))

    @torch.no_grad()
    def encode_joint(self, images: torch.Tensor, prompts: list[str]) -> torch.Tensor:
        """SmolVLM2: uint8 (B, M, 3, H, W) + prompts -> (B, N, D)."""
        return self.smolvlm2(images.to(self.device), list(prompts))

    def save_extras(self, path: Path) -> None:
        """Architecture configs and tokenizers of the transformers towers (weights go in the state dict)."""
        if self.siglip2_vision is not None or self.siglip2_text is not None:
            d = path / "siglip2"
            d.mkdir(parents=True, exist_ok=True)
            tower = self.siglip2_text or self.siglip2_vision
            with quiet_transformers():  # its diff against SiglipTextConfig() warns about that default's ids
                tower.hf_config.save_pretrained(str(d))
            if self.siglip2_vision is not None:
                write_processor_config(d, self.siglip2_vision.processor_config)
            if self.siglip2_text is not None and isinstance(self.siglip2_text.tokenizer, HFTokenizer):
                self.siglip2_text.tokenizer.save(d)
        for name in ("smollm2", "smolvlm2"):
            enc = getattr(self, name)
            if enc is not None:
                (path / name).mkdir(parents=True, exist_ok=True)
                enc.save_extras(path / name)

    def parameter_counts(self) -> dict[str, int]:
        names = ("dinov3", "siglip2_vision", "siglip2_text", "smollm2", "smolvlm2")
        return {
            n: sum(p.numel() for p in getattr(self, n).parameters())
            for n in names
            if getattr(self, n) is not None
        }


def _saved_width(saved: Path | None, default: int) -> int:
    if saved is None or not (saved / "config.json").is_file():
        return default
    import json

    return int(json.loads((saved / "config.json").read_text())["hidden_size"])
