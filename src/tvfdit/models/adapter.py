"""The adapter: aligns image patch tokens with the prompt's tokens.

``img = GatedRMS(Linear(Dv -> D)(vision))`` + camera and frame embeddings,
``txt = GatedRMS(Linear(Dt -> D)(text))``, then pre-norm decoder blocks on the text tokens
(self-attention, cross-attention with the image tokens as keys/values, FFN). Output: (B, L, D).
"""

from __future__ import annotations

import torch
from torch import nn

from tvfdit.config import AdapterConfig
from tvfdit.layers import Attention, GatedRMSNorm, Mlp, RMSNorm


class DecoderBlock(nn.Module):
    """Pre-norm transformer decoder block: self-attn, cross-attn to ``context``, FFN."""

    def __init__(self, cfg: AdapterConfig) -> None:
        super().__init__()
        d = cfg.width
        self.norm1 = RMSNorm(d)
        self.self_attn = Attention(d, cfg.heads, dropout=cfg.dropout)
        self.norm2 = RMSNorm(d)
        self.cross_attn = Attention(d, cfg.heads, dropout=cfg.dropout)
        self.norm3 = RMSNorm(d)
        self.mlp = Mlp(d, cfg.ffn, cfg.activation, cfg.leaky_slope, cfg.dropout)

    def forward(self, x: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        """``x`` (B, L, D) queries, ``context`` (B, N, D) image tokens -> (B, L, D)."""
        x = x + self.self_attn(self.norm1(x))
        x = x + self.cross_attn(self.norm2(x), context=context)
        return x + self.mlp(self.norm3(x))


def patch_position_table(num_patches: int, dim: int) -> torch.Tensor:
    """(P, D) fixed 2-D sine-cosine embedding of a square patch grid (row-major, as the encoders
    emit their patches): the first D/2 channels encode the row, the last D/2 the column, each with
    D/4 geometric frequencies from one cycle over the grid down towards 1/10000 of one (as in MAE)."""
    side = round(num_patches**0.5)
    if num_patches < 1 or side * side != num_patches or dim % 4:
        raise ValueError(
            f"patch positions need a square grid and width % 4 == 0, got P={num_patches}, D={dim}"
        )
    freq = 1.0 / 10000 ** (torch.arange(dim // 4, dtype=torch.float64) / (dim // 4))
    coords = torch.arange(side, dtype=torch.float64)
    ang = coords[:, None] * freq[None, :] * (2 * torch.pi / side)  # (side, D/4)
    enc = torch.cat([ang.sin(), ang.cos()], dim=1)  # (side, D/2)
    row = enc[:, None, :].expand(side, side, -1)
    col = enc[None, :, :].expand(side, side, -1)
    return torch.cat([row, col], dim=-1).reshape(num_patches, dim).float()


class Adapter(nn.Module):
    def __init__(
        self,
        cfg: AdapterConfig,
        vision_dim: int,
        text_dim: int,
        n_cameras: int,
        n_frames: int,
        num_patches: int = 0,
    ) -> None:
        super().__init__()
        d = cfg.width
        self.cfg = cfg
        self.img_proj = nn.Linear(vision_dim, d)
        self.img_norm = GatedRMSNorm(d)
        self.txt_proj = nn.Linear(text_dim, d)
        self.txt_norm = GatedRMSNorm(d)
        self.camera_emb = nn.Parameter(torch.randn(n_cameras, d) * 0.02)
        self.frame_emb = nn.Parameter(torch.randn(n_frames, d) * 0.02)
        if cfg.patch_position:  # a buffer, not saved: rebuilt from the config
            self.register_buffer("patch_pos", patch_position_table(num_patches, d), persistent=False)
        else:
            self.patch_pos = None
        self.blocks = nn.ModuleList(DecoderBlock(cfg) for _ in range(cfg.layers))
        self.norm = RMSNorm(d)

    def image_tokens(self, vision: torch.Tensor) -> torch.Tensor:
        """(B, T, C, P, Dv) encoder tokens -> (B, T*C*P, D) projected, gated-normalised, embedded."""
        b, t, c, p, _ = vision.shape
        x = self.img_norm(self.img_proj(vision.to(self.img_proj.weight.dtype)))  # (B, T, C, P, D)
        x = x + self.frame_emb[None, :t, None, None, :] + self.camera_emb[None, None, :c, None, :]
        if self.patch_pos is not None:
            if self.patch_pos.shape[0] != p:
                raise ValueError(
                    f"the adapter's patch positions are for {self.patch_pos.shape[0]} patches, got {p}"
                )
            x = x + self.patch_pos.to(x.dtype)
        return x.reshape(b, t * c * p, -1)

    def forward(self, vision: torch.Tensor, text: torch.Tensor) -> torch.Tensor:
        """``vision`` (B, T, C, P, Dv), ``text`` (B, L, Dt) -> task-conditioned tokens (B, L, D)."""
        img = self.image_tokens(vision)
        x = self.txt_norm(self.txt_proj(text.to(self.txt_proj.weight.dtype)))  # (B, L, D)
        for block in self.blocks:
            x = block(x, img)
        return self.norm(x)
