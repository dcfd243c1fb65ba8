"""What the prompt selects: the adapter's cross-attention probabilities, for explanation only.

In the adapter the prompt's text tokens are the queries and the image patch tokens of every frame and
camera are the keys (:class:`~tvfdit.models.adapter.DecoderBlock`). Row ``l`` of a block's map is
``softmax(q_l K^T / sqrt(d))`` over all T*C*P image tokens: how much of prompt token ``l``'s update
each patch supplies. The paper's argument is that patches semantically aligned with the prompt
become strongly correlated with it through these inner products, so a row shows where in the
cameras a word of the prompt looks.

The policy's own forward pass keeps its fused ``F.scaled_dot_product_attention``, which never forms
the probabilities. :func:`adapter_attention` runs that same forward (so every block sees exactly the
inputs it sees in the policy) with a forward hook on each block's cross-attention that recomputes
``softmax(QK^T/sqrt(d))`` in plain torch from the block's own query projection and the keys it was
given. Nothing is hooked outside the call: the fast path stays as it is.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch

from tvfdit.config import ConfigError


@dataclass
class AttentionMaps:
    """The cross-attention of one observation's prompt to its image tokens.

    ``probs`` float32 (layers, B, heads, L, T, C, P): per adapter block, the softmax over the T*C*P
    image tokens (frame-major: slot t, camera c, patch p in the encoders' row-major grid; each
    (layer, b, head, l) sums to 1 over (T, C, P)). ``tokens`` the L prompt-token labels of sample 0;
    ``mask`` (B, L) bool: True for the prompt's real tokens (False: padding, or unknown for a
    deployment checkpoint without a text tower, where every token counts as real).
    """

    probs: torch.Tensor
    tokens: list[str]
    mask: torch.Tensor
    cameras: tuple[str, ...]

    @property
    def grid(self) -> int:
        """The side of the square patch grid (14 for 224 px / 16 px patches)."""
        return math.isqrt(self.probs.shape[-1])

    def head_mean(self, layer: int = -1) -> torch.Tensor:
        """(B, L, T, C, P): block ``layer``'s map averaged over its heads (the maps ``tvfdit explain``
        draws, from the last block by default)."""
        return self.probs[layer].mean(dim=1)

    def prompt_mean(self, layer: int = -1) -> torch.Tensor:
        """(B, T, C, P): :meth:`head_mean` averaged over the prompt's real tokens (padding left out)."""
        maps = self.head_mean(layer)  # (B, L, T, C, P)
        w = self.mask.to(maps.dtype)[:, :, None, None, None]  # (B, L, 1, 1, 1)
        return (maps * w).sum(1) / w.sum(1).clamp_min(1)


def cross_attention_probs(attn: Any, x: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
    """softmax(QK^T / sqrt(d)) of :class:`~tvfdit.layers.Attention` ``attn`` for queries from ``x``
    (B, Q, D) and keys ``k`` (B, nh, N, hd), in fp32 -> (B, nh, Q, N)."""
    q = attn.split_heads(attn.q(x)).float()  # (B, nh, Q, hd)
    scores = q @ k.float().transpose(-1, -2) / math.sqrt(attn.head_dim)  # (B, nh, Q, N)
    return scores.softmax(dim=-1)


def token_labels(tokenizer: Any, prompts: list[str]) -> tuple[list[str], torch.Tensor]:
    """The text tower's tokens of ``prompts[0]`` as short strings, and the (B, L) mask of real tokens."""
    enc = tokenizer(prompts)
    ids, mask = enc["input_ids"], enc["attention_mask"].bool()
    hf = getattr(tokenizer, "tok", None)  # an HFTokenizer wraps a transformers tokenizer
    if hf is not None:
        labels = [str(t) for t in hf.convert_ids_to_tokens(ids[0].tolist())]
    else:  # ByteTokenizer: ids 3..258 are bytes, 1 is EOS, 0 PAD
        special = {tokenizer.pad_id: "<pad>", tokenizer.eos_id: "</s>", tokenizer.unk_id: "<unk>"}
        labels = [
            special[i] if i in special else bytes([i - tokenizer.offset]).decode("utf-8", errors="replace")
            for i in ids[0].tolist()
        ]
    return labels, mask


@torch.no_grad()
def adapter_attention(policy: Any, obs: Mapping[str, Any]) -> AttentionMaps:
    """The adapter's cross-attention maps of observation ``obs`` (``{"images": {camera: uint8 (B, T, 3,
    H, W)}, "prompt": [B str]}``, as :meth:`~tvfdit.models.TVFDiTPolicy.condition` takes it)."""
    adapter = policy.adapter
    if adapter is None:
        raise ConfigError(
            f"preset {policy.config.name!r} has no adapter (the SmolVLM2 baseline encodes images and prompt "
            "jointly): there is no prompt-to-image cross-attention to draw; explain an adapter policy"
        )
    maps: list[torch.Tensor] = []

    def hook(module: Any, args: tuple, kwargs: dict, output: Any) -> None:
        x = args[0] if args else kwargs["x"]
        maps.append(cross_attention_probs(module, x, kwargs["kv"][0]))

    handles = [b.cross_attn.register_forward_hook(hook, with_kwargs=True) for b in adapter.blocks]
    try:
        policy.condition(obs)
    finally:
        for h in handles:
            h.remove()
    if not maps:
        raise ConfigError(
            f"preset {policy.config.name!r} has an adapter with 0 layers: it has no cross-attention"
        )
    cfg = policy.config
    probs = torch.stack(maps)  # (layers, B, nh, L, T*C*P)
    probs = probs.unflatten(-1, (cfg.n_frames, len(cfg.cameras), -1))  # (layers, B, nh, L, T, C, P)
    b, length = probs.shape[1], probs.shape[3]
    text = policy.encoders.text_tower
    if text is not None and "text_features" not in obs:
        tokens, mask = token_labels(text.tokenizer, list(obs["prompt"]))
    else:
        tokens, mask = [f"#{i}" for i in range(length)], torch.ones(b, length, dtype=torch.bool)
    return AttentionMaps(probs, tokens, mask.to(probs.device), tuple(cfg.cameras))
