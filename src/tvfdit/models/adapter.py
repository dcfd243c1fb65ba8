"""The adapter: aligns image patch tokens with the prompt's tokens.

``img = GatedRMS(Linear(Dv -> D)(vision))`` + camera and frame embeddings,
``txt = GatedRMS(Linear(Dt -> D)(text))``, then pre-norm decoder blocks on the text tokens
(self-attention, cross-attention with the image tokens as keys/values, FFN). Output: (B, L, D).

Keys and values are linear in the image tokens, and a frame's token differs between history slots
only by the frame embedding. So inference computes each frame's share once (:meth:`Adapter.frame_kv`)
and, at every control step, adds the share of the slot the frame now sits in
(:meth:`Adapter.history_kv`): a step projects only its new frames.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from tvfdit.config import AdapterConfig
from tvfdit.layers import Attention, GatedRMSNorm, Mlp, RMSNorm

KV = tuple[torch.Tensor, torch.Tensor]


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

    def forward(self, x: torch.Tensor, kv: KV) -> torch.Tensor:
        """``x`` (B, L, D) queries, ``kv`` the image tokens' keys/values (two (B, nh, N, hd)) -> (B, L, D)."""
        x = x + self.self_attn(self.norm1(x))
        x = x + self.cross_attn(self.norm2(x), kv=kv)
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

    def _patch_positions(self, x: torch.Tensor) -> torch.Tensor:
        """``x`` (..., P, D) plus the fixed patch positions, if the config has them."""
        if self.patch_pos is None:
            return x
        if self.patch_pos.shape[0] != x.shape[-2]:
            raise ValueError(
                f"the adapter's patch positions are for {self.patch_pos.shape[0]} patches, got {x.shape[-2]}"
            )
        return x + self.patch_pos.to(x.dtype)

    def project(self, vision: torch.Tensor) -> torch.Tensor:
        """(..., P, Dv) encoder tokens -> (..., P, D) projected and gated-normalised."""
        return self.img_norm(self.img_proj(vision.to(self.img_proj.weight.dtype)))

    def image_tokens(self, projected: torch.Tensor) -> torch.Tensor:
        """(B, T, C, P, D) :meth:`project` tokens -> (B, T*C*P, D) with frame, camera (and patch)
        embeddings."""
        b, t, c, p, _ = projected.shape
        x = projected + self.frame_emb[None, :t, None, None, :] + self.camera_emb[None, None, :c, None, :]
        return self._patch_positions(x).reshape(b, t * c * p, -1)

    def image_kv(self, projected: torch.Tensor) -> list[KV]:
        """(B, T, C, P, D) :meth:`project` tokens -> each decoder block's cross-attention keys/values."""
        img = self.image_tokens(projected)
        return [block.cross_attn.kv(img) for block in self.blocks]

    def frame_kv(self, projected: torch.Tensor, cameras: Sequence[int]) -> list[KV]:
        """Each decoder block's cross-attention keys and values of single frames, without the frame
        (history slot) embedding's share and without the bias.

        ``projected`` (F, P, D) :meth:`project` tokens of F frames, ``cameras`` their camera indices ->
        per block two (F, P, D). :meth:`history_kv` completes them for the slots the frames occupy."""
        x = self._patch_positions(projected + self.camera_emb[list(cameras)][:, None, :])
        return [(F.linear(x, b.cross_attn.k.weight), F.linear(x, b.cross_attn.v.weight)) for b in self.blocks]

    def history_kv(self, frames: Sequence[Sequence[KV]], slots: Sequence[int]) -> list[KV]:
        """The keys/values :meth:`image_kv` would compute from the image tokens of one observation.

        ``frames[i]`` is one frame's :meth:`frame_kv` (per block two (P, D)), listed in token order
        (frame-major: slot, then camera, as ``vision`` (1, T, C, P, Dv)), and ``slots[i]`` its history
        slot t. Returns per block two (1, heads, T*C*P, D/heads), ready for ``forward``.
        """
        emb = self.frame_emb[list(slots)]  # (F, D)
        out = []
        for j, block in enumerate(self.blocks):
            attn = block.cross_attn
            k = torch.stack([f[j][0] for f in frames])  # (F, P, D), a new tensor: add in place
            v = torch.stack([f[j][1] for f in frames])
            k += F.linear(emb, attn.k.weight, attn.k.bias)[:, None]
            v += F.linear(emb, attn.v.weight, attn.v.bias)[:, None]
            d = k.shape[-1]
            out.append((attn.split_heads(k.reshape(1, -1, d)), attn.split_heads(v.reshape(1, -1, d))))
        return out

    def forward(self, text: torch.Tensor, kv: Sequence[KV]) -> torch.Tensor:
        """``text`` (B, L, Dt) prompt features attending to the image tokens' per-block keys/values ``kv``
        (:meth:`image_kv` of :meth:`project`, or :meth:`history_kv`) -> task-conditioned tokens (B, L, D)."""
        x = self.txt_norm(self.txt_proj(text.to(self.txt_proj.weight.dtype)))  # (B, L, D)
        for block, block_kv in zip(self.blocks, kv, strict=True):
            x = block(x, block_kv)
        return self.norm(x)
