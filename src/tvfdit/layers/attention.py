"""Multi-head attention on fused scaled-dot-product attention, self or cross.

For cross-attention the keys/values of a fixed context can be computed once with :meth:`Attention.kv`
and passed to every later call (the action expert reuses them for all denoising steps).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class Attention(nn.Module):
    def __init__(self, dim: int, heads: int, context_dim: int | None = None, dropout: float = 0.0) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"Attention: dim {dim} is not divisible by {heads} heads")
        self.heads = heads
        self.head_dim = dim // heads
        self.q = nn.Linear(dim, dim)
        self.k = nn.Linear(context_dim or dim, dim)
        self.v = nn.Linear(context_dim or dim, dim)
        self.proj = nn.Linear(dim, dim)
        self.dropout = dropout

    def split_heads(self, x: torch.Tensor) -> torch.Tensor:
        """(B, N, D) -> (B, nh, N, hd)."""
        b, n, _ = x.shape
        return x.view(b, n, self.heads, self.head_dim).transpose(1, 2)  # (B, nh, N, hd)

    def kv(self, context: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Keys and values of ``context`` (B, N, Dc) -> two (B, nh, N, hd)."""
        return self.split_heads(self.k(context)), self.split_heads(self.v(context))

    def forward(
        self,
        x: torch.Tensor,
        context: torch.Tensor | None = None,
        kv: tuple[torch.Tensor, torch.Tensor] | None = None,
        key_padding_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``x`` (B, Q, D) attends to ``context`` (B, N, Dc), to precomputed ``kv``, or to itself.

        ``key_padding_mask`` (B, N) is True where a key is padding (ignored).
        """
        b, q_len, d = x.shape
        q = self.split_heads(self.q(x))  # (B, nh, Q, hd)
        k, v = kv if kv is not None else self.kv(x if context is None else context)
        mask = None
        if key_padding_mask is not None:
            mask = (~key_padding_mask)[:, None, None, :]  # (B, 1, 1, N), True = attend
        p = self.dropout if self.training else 0.0
        out = F.scaled_dot_product_attention(q, k.to(q.dtype), v.to(q.dtype), attn_mask=mask, dropout_p=p)
        out = out.transpose(1, 2).reshape(b, q_len, d)  # (B, Q, D)
        return self.proj(out)
