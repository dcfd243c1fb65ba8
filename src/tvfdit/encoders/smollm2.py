"""SmolLM2 (``LlamaForCausalLM``) hidden states as the text tower (baseline ii)."""

from __future__ import annotations

from pathlib import Path

import torch

from tvfdit.config import SmolLM2Config
from tvfdit.encoders.frozen import FrozenModule
from tvfdit.encoders.hub import resolve_pretrained
from tvfdit.encoders.tokenizer import ByteTokenizer, HFTokenizer, TextConvention


def smollm2_convention(hub_id: str) -> TextConvention:
    """SmolLM2's model cards: the base models (``HuggingFaceTB/SmolLM2-135M``) are prompted with plain
    text (``tokenizer.encode("Gravity is")``: no template, the special tokens its tokenizer adds,
    none), the ``-Instruct`` ones through the chat template as a user turn. Case is kept. Pads go
    on the right, after the prompt: the model is causal, so they never reach the prompt's states."""
    return TextConvention(chat="instruct" in hub_id.lower(), padding_side="right", pad_id=-1)


def llama_config(cfg: SmolLM2Config):
    from transformers import LlamaConfig

    return LlamaConfig(
        hidden_size=cfg.width,
        intermediate_size=cfg.ffn,
        num_hidden_layers=cfg.layers,
        num_attention_heads=cfg.heads,
        num_key_value_heads=cfg.kv_heads,
        vocab_size=cfg.vocab_size,
        max_position_embeddings=8192,
        rope_theta=100000.0,
        rms_norm_eps=1e-5,
        tie_word_embeddings=True,
    )


class SmolLM2TextEncoder(FrozenModule):
    """prompts -> (B, L, 576) last hidden states (right-padded to L; causal, so pads do not leak back)."""

    def __init__(self, cfg: SmolLM2Config, weights: str = "random", saved: Path | None = None) -> None:
        super().__init__()
        from transformers import LlamaConfig, LlamaForCausalLM

        tok = None
        if saved is not None:
            self.model = LlamaForCausalLM(LlamaConfig.from_pretrained(str(saved)))
            if (saved / "tokenizer_config.json").exists():
                tok = HFTokenizer.from_dir(saved, cfg.text_length, smollm2_convention(cfg.hub_id))
        elif weights == "pretrained":
            local = resolve_pretrained(cfg.hub_id, component="SmolLM2")
            self.model = LlamaForCausalLM.from_pretrained(str(local))
            tok = HFTokenizer.from_dir(local, cfg.text_length, smollm2_convention(cfg.hub_id))
        else:
            self.model = LlamaForCausalLM(llama_config(cfg))
        self.cfg = cfg
        self.tokenizer = tok or ByteTokenizer(cfg.text_length)
        self.out_dim = int(self.model.config.hidden_size)
        self.length = cfg.text_length
        self.freeze()

    @torch.no_grad()
    def forward(self, prompts: list[str]) -> torch.Tensor:
        enc = self.tokenizer(prompts)
        out = self.model.model(
            input_ids=enc["input_ids"].to(self.device), attention_mask=enc["attention_mask"].to(self.device)
        )
        return out.last_hidden_state  # (B, L, D)

    def save_extras(self, path: Path) -> None:
        self.model.config.save_pretrained(str(path))
        if isinstance(self.tokenizer, HFTokenizer):
            self.tokenizer.save(path)
