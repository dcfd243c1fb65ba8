"""The adapter: aligns image patch tokens with the prompt's tokens.

``img = GatedRMS(Linear(Dv -> D)(vision))`` + camera and frame embeddings,
``txt = GatedRMS(Linear(Dt -> D)(text))``, then pre-norm decoder blocks on the text tokens
(self-attention, cross-attention with the image tokens as keys/values, FFN). Output: (B, L, D), or
(B, L + C*K, D) with ``readout_tokens`` K: per camera, K tokens read out of the current frame's
projected tokens by a position-specific linear map, appended after the text tokens.

Keys and values are linear in the image tokens, and a frame's token differs between history slots
only by the frame embedding. So inference computes each frame's share once (:meth:`Adapter.frame_kv`)
and, at every control step, adds the share of the slot the frame now sits in
(:meth:`Adapter.history_kv`): a step projects only its new frames. A frame is new only as the
current frame, so its read-out tokens are computed then too.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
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

    def forward(
        self,
        x: torch.Tensor,
        context: torch.Tensor | None,
        kv: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """``x`` (B, L, D) queries, ``context`` (B, N, D) image tokens or their ``kv`` -> (B, L, D)."""
        x = x + self.self_attn(self.norm1(x))
        x = x + self.cross_attn(self.norm2(x), context=context, kv=kv)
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
        self.readout_reduce: nn.Linear | None = None
        self.readout: nn.ModuleList | None = None
        if cfg.readout_tokens:
            if num_patches < 1:
                raise ValueError("the adapter's read-out tokens need the encoder's patch count (num_patches)")
            self.readout_reduce = nn.Linear(d, cfg.readout_rank)
            self.readout = nn.ModuleList(
                nn.Linear(num_patches * cfg.readout_rank, cfg.readout_tokens * d) for _ in range(n_cameras)
            )
            for lin in (self.readout_reduce, *self.readout):
                nn.init.normal_(lin.weight, std=0.02)
                nn.init.zeros_(lin.bias)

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

    def image_tokens(self, vision: torch.Tensor, projected: torch.Tensor | None = None) -> torch.Tensor:
        """(B, T, C, P, Dv) encoder tokens (or their :meth:`project`) -> (B, T*C*P, D) projected,
        gated-normalised, embedded."""
        x = self.project(vision) if projected is None else projected  # (B, T, C, P, D)
        b, t, c, p, _ = x.shape
        x = x + self.frame_emb[None, :t, None, None, :] + self.camera_emb[None, None, :c, None, :]
        return self._patch_positions(x).reshape(b, t * c * p, -1)

    def readout_tokens(self, projected: torch.Tensor, cameras: Sequence[int]) -> torch.Tensor:
        """``projected`` (N, P, D) :meth:`project` tokens of N frames of the cameras ``cameras`` ->
        their read-out tokens (N, K, D)."""
        if self.readout is None or self.readout_reduce is None:
            raise ValueError("this adapter has no read-out tokens (AdapterConfig.readout_tokens=0)")
        n, p, d = projected.shape
        want = self.readout[0].in_features // self.cfg.readout_rank
        if p != want:
            raise ValueError(f"the adapter's read-out is for {want} patches per frame, got {p}")
        r = self.readout_reduce(projected).reshape(n, -1)  # (N, P*rank)
        groups: dict[int, list[int]] = {}
        for i, c in enumerate(cameras):
            groups.setdefault(c, []).append(i)
        parts = [self.readout[c](r[idx]) for c, idx in groups.items()]  # one Linear call per camera
        order = torch.tensor([i for idx in groups.values() for i in idx], device=r.device)
        return torch.cat(parts)[order.argsort()].view(n, -1, d)

    def frame_kv(
        self, vision: torch.Tensor, cameras: Sequence[int]
    ) -> tuple[list[tuple[torch.Tensor, torch.Tensor]], torch.Tensor | None]:
        """Each decoder block's cross-attention keys and values of single frames, without the frame
        (history slot) embedding's share and without the bias, and the frames' read-out tokens.

        ``vision`` (F, P, Dv) encoder tokens of F frames, ``cameras`` their camera indices -> (per
        block two (F, P, D), read-out tokens (F, K, D) or None without them). :meth:`history_kv`
        completes the keys/values for the slots the frames occupy."""
        x = self.project(vision)  # (F, P, D)
        readout = self.readout_tokens(x, cameras) if self.readout is not None else None
        x = self._patch_positions(x + self.camera_emb[list(cameras)][:, None, :])
        kv = [(F.linear(x, b.cross_attn.k.weight), F.linear(x, b.cross_attn.v.weight)) for b in self.blocks]
        return kv, readout

    def history_kv(
        self, frames: Sequence[Sequence[tuple[torch.Tensor, torch.Tensor]]], slots: Sequence[int]
    ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """The keys/values :meth:`forward` would compute from the image tokens of one observation.

        ``frames[i]`` is one frame's :meth:`frame_kv` (per block two (P, D)), listed in token order
        (frame-major: slot, then camera, as ``vision`` (1, T, C, P, Dv)), and ``slots[i]`` its history
        slot t. Returns per block two (1, heads, T*C*P, D/heads), ready for ``forward(kv=...)``.
        """
        emb = self.frame_emb[list(slots)]  # (F, D)
        out = []
        for j, block in enumerate(self.blocks):
            attn = block.cross_attn
            k = torch.stack([f[j][0] for f in frames])  # (F, P, D), a new tensor: add in place
            v = torch.stack([f[j][1] for f in frames])
            k += F.linear(emb, attn.k.weight, attn.k.bias)[:, None]
            v += F.linear(emb, attn.v.weight, attn.v.bias)[:, None]
            out.append(
                (attn._split(k.reshape(1, -1, k.shape[-1])), attn._split(v.reshape(1, -1, v.shape[-1])))
            )
        return out

    def forward(
        self,
        vision: torch.Tensor | None,
        text: torch.Tensor,
        kv: Sequence[tuple[torch.Tensor, torch.Tensor]] | None = None,
        readout: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``vision`` (B, T, C, P, Dv) or its per-block keys/values ``kv`` (:meth:`history_kv`) and
        the current frames' read-out tokens ``readout`` (B, C*K, D) (:meth:`frame_kv`), ``text``
        (B, L, Dt) -> task-conditioned tokens (B, L, D), with the read-out tokens (B, L + C*K, D)."""
        img = None
        if kv is None:
            projected = self.project(vision)  # (B, T, C, P, D)
            img = self.image_tokens(vision, projected)
            if self.readout is not None:
                b, _, c, p, d = projected.shape
                current = projected[:, -1].reshape(b * c, p, d)
                readout = self.readout_tokens(current, list(range(c)) * b).reshape(b, -1, d)
        elif self.readout is not None and readout is None:
            raise ValueError("this adapter has read-out tokens: pass the current frames' readout with kv")
        x = self.txt_norm(self.txt_proj(text.to(self.txt_proj.weight.dtype)))  # (B, L, D)
        for j, block in enumerate(self.blocks):
            x = block(x, img, None if kv is None else kv[j])
        x = self.norm(x)
        return x if self.readout is None else torch.cat([x, readout.to(x.dtype)], dim=1)
