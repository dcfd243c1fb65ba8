"""The action expert: a DiT over the action chunk with AdaLN-Zero and cross-attention.

Projection 1: ``Linear(A -> D)`` + learned position embedding over the H steps (with
``action_patch`` p > 1, ``Linear(p*A -> D)`` over H/p tokens of p consecutive actions each). Projection 2:
sinusoidal embedding of tau -> MLP -> c (B, D), the AdaLN conditioning. Blocks 0, 2, 4, 6 (every
``cross_every``-th) also cross-attend to the condition tokens, which enter only there. Projection 3:
final AdaLN + ``Linear(D -> A)`` (``D -> p*A``; zero-initialised) -> velocity. All zero-initialisation is in
:meth:`ActionExpert.initialize_weights`: a fresh block is the identity and a fresh expert outputs 0.
"""

from __future__ import annotations

import torch
from torch import nn

from tvfdit.config import ActionExpertConfig
from tvfdit.layers import Attention, Mlp, make_activation, modulate, timestep_embedding

KV = tuple[torch.Tensor, torch.Tensor]


class DiTBlock(nn.Module):
    """AdaLN-Zero block: gated self-attention, optional cross-attention, gated FFN."""

    def __init__(self, cfg: ActionExpertConfig, cross: bool) -> None:
        super().__init__()
        d = cfg.width
        self.norm1 = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.attn = Attention(d, cfg.heads, dropout=cfg.dropout)
        self.norm2 = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.mlp = Mlp(d, cfg.ffn, cfg.activation, cfg.leaky_slope, cfg.dropout)
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(d, 6 * d))
        self.cross_norm = nn.LayerNorm(d, eps=1e-6) if cross else None
        self.cross_attn = Attention(d, cfg.heads, dropout=cfg.dropout) if cross else None

    def forward(self, x: torch.Tensor, mod: torch.Tensor, kv: KV | None = None) -> torch.Tensor:
        """``x`` (B, H, D), ``mod = modulation(c)`` (B, 6D) of the time conditioning c
        (:meth:`ActionExpert.time_modulations`), ``kv`` the cross-attention keys/values (cross blocks
        only)."""
        shift1, scale1, gate1, shift2, scale2, gate2 = mod.chunk(6, dim=-1)  # 6 x (B, D)
        x = x + gate1.unsqueeze(1) * self.attn(modulate(self.norm1(x), shift1, scale1))
        if self.cross_attn is not None:
            x = x + self.cross_attn(self.cross_norm(x), kv=kv)
        return x + gate2.unsqueeze(1) * self.mlp(modulate(self.norm2(x), shift2, scale2))


class FinalLayer(nn.Module):
    def __init__(self, d: int, out_dim: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(d, 2 * d))
        self.linear = nn.Linear(d, out_dim)

    def forward(self, x: torch.Tensor, mod: torch.Tensor) -> torch.Tensor:
        """``x`` (B, H, D), ``mod = modulation(c)`` (B, 2D) -> (B, H, out_dim)."""
        shift, scale = mod.chunk(2, dim=-1)
        return self.linear(modulate(self.norm(x), shift, scale))


class ActionExpert(nn.Module):
    def __init__(self, cfg: ActionExpertConfig, action_dim: int, chunk_size: int) -> None:
        super().__init__()
        d = cfg.width
        self.cfg = cfg
        p = cfg.action_patch
        if chunk_size % p:
            raise ValueError(f"chunk_size={chunk_size} is not a multiple of action_patch={p}")
        self.action_in = nn.Linear(p * action_dim, d)
        self.pos_emb = nn.Parameter(torch.zeros(chunk_size // p, d))
        self.time_mlp = nn.Sequential(
            nn.Linear(cfg.time_embed_dim, d),
            make_activation(cfg.activation, cfg.leaky_slope),
            nn.Linear(d, d),
        )
        cross = set(cfg.cross_blocks)
        self.blocks = nn.ModuleList(DiTBlock(cfg, cross=i in cross) for i in range(cfg.layers))
        self.final = FinalLayer(d, p * action_dim)
        self.initialize_weights()

    def initialize_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)
        nn.init.normal_(self.pos_emb, std=0.02)
        for lin in self.time_mlp:
            if isinstance(lin, nn.Linear):
                nn.init.normal_(lin.weight, std=0.02)
        for block in self.blocks:  # AdaLN-Zero: gates (and shifts/scales) start at 0
            nn.init.zeros_(block.modulation[-1].weight)
            nn.init.zeros_(block.modulation[-1].bias)
            if block.cross_attn is not None:  # so that a fresh block is the identity
                nn.init.zeros_(block.cross_attn.proj.weight)
        nn.init.zeros_(self.final.modulation[-1].weight)
        nn.init.zeros_(self.final.modulation[-1].bias)
        nn.init.zeros_(self.final.linear.weight)
        nn.init.zeros_(self.final.linear.bias)

    def precompute_kv(self, cond: torch.Tensor) -> list[KV | None]:
        """Cross-attention keys/values of the condition tokens (B, N, D), once per chunk."""
        return [b.cross_attn.kv(cond) if b.cross_attn is not None else None for b in self.blocks]

    def time_modulations(self, tau: torch.Tensor) -> list[torch.Tensor]:
        """AdaLN modulations of every block and the final layer for flow times ``tau`` (N,).

        The denoising loop knows all its times in advance: computing them for all steps in one batch
        reads these weights once per chunk instead of once per step.
        """
        c = self.time_mlp(timestep_embedding(tau, self.cfg.time_embed_dim).to(self.action_in.weight.dtype))
        return [b.modulation(c) for b in self.blocks] + [self.final.modulation(c)]

    def forward(
        self,
        x: torch.Tensor,
        tau: torch.Tensor,
        cond: torch.Tensor | None = None,
        kv: list[KV | None] | None = None,
        mods: list[torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """Velocity (B, H, A) of the noisy chunk ``x`` (B, H, A) at flow time ``tau`` (B,).

        Give either the condition tokens ``cond`` (B, N, D) or their precomputed ``kv``; ``mods`` are the
        precomputed :meth:`time_modulations` of ``tau`` (then ``tau`` itself is not used).
        """
        if kv is None:
            if cond is None:
                raise ValueError("ActionExpert.forward needs cond or kv")
            kv = self.precompute_kv(cond)
        b, steps, a = x.shape
        p = self.cfg.action_patch
        if steps % p:
            raise ValueError(f"the chunk has {steps} steps, not a multiple of action_patch={p}")
        tokens = x.reshape(b, steps // p, p * a).to(self.action_in.weight.dtype)  # p actions per token
        h = self.action_in(tokens) + self.pos_emb[: steps // p]  # (B, H/p, D)
        if mods is None:
            mods = self.time_modulations(tau)  # per block (B, 6D), final (B, 2D)
        for block, block_kv, mod in zip(self.blocks, kv, mods):
            h = block(h, mod, block_kv)
        return self.final(h, mods[-1]).reshape(b, steps, a)
