"""DINOv3 through timm: patch tokens with the prefix (class + register) tokens dropped."""

from __future__ import annotations

import torch

from tvfdit.config import DinoV3Config
from tvfdit.encoders.frozen import FrozenModule
from tvfdit.encoders.hub import PretrainedWeightsError, resolve_pretrained
from tvfdit.encoders.preprocess import IMAGENET_MEAN, IMAGENET_STD, normalize_image


class DinoV3Encoder(FrozenModule):
    """uint8-free core: takes (N, 3, S, S) in [0, 1] at ``cfg.image_size`` -> (N, P, D) patch tokens."""

    def __init__(self, cfg: DinoV3Config, weights: str = "random") -> None:
        super().__init__()
        import timm

        self.cfg = cfg
        kwargs = dict(cfg.model_kwargs)
        kwargs.update(img_size=cfg.image_size, num_classes=0)
        if weights == "pretrained":
            local = resolve_pretrained(
                cfg.hub_id, component="DINOv3", allow_patterns=["*.json", "*.safetensors"]
            )
            files = sorted(local.glob("*.safetensors"))
            if not files:
                raise PretrainedWeightsError(f"DINOv3: no *.safetensors file in {local}")
            self.model = timm.create_model(
                cfg.model_name, pretrained=True, pretrained_cfg_overlay={"file": str(files[0])}, **kwargs
            )
        else:
            self.model = timm.create_model(cfg.model_name, pretrained=False, **kwargs)
        self.num_prefix = int(self.model.num_prefix_tokens)
        self.out_dim = int(self.model.embed_dim)
        self.num_patches = (cfg.image_size // 16) ** 2
        self.freeze()

    @torch.no_grad()
    def forward(self, x01: torch.Tensor) -> torch.Tensor:
        """(N, 3, S, S) in [0, 1] -> (N, P, D)."""
        x = normalize_image(x01, IMAGENET_MEAN, IMAGENET_STD).to(self.dtype)
        tokens = self.model.forward_features(x)  # (N, prefix + P, D)
        return tokens[:, self.num_prefix :]
