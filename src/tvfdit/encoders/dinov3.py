"""DINOv3 through timm: patch tokens with the prefix (class + register) tokens dropped."""

from __future__ import annotations

import torch

from tvfdit.config import DinoV3Config
from tvfdit.encoders.frozen import FrozenModule
from tvfdit.encoders.hub import PretrainedWeightsError, resolve_pretrained
from tvfdit.encoders.preprocess import timm_transform


class DinoV3Encoder(FrozenModule):
    """(N, 3, S, S) normalised pixels at ``cfg.image_size`` -> (N, P, D) patch tokens.

    :attr:`transform` makes those pixels from uint8 camera images as timm's eval transform of the
    model's ``pretrained_cfg`` does (bicubic, shorter edge to S, centre crop, ImageNet mean/std).
    """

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
        self.transform = timm_transform(self.model, cfg.image_size)
        self.freeze()

    @torch.no_grad()
    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        """(N, 3, S, S) from :attr:`transform` -> (N, P, D)."""
        tokens = self.model.forward_features(pixels.to(self.dtype))  # (N, prefix + P, D)
        return tokens[:, self.num_prefix :]
