"""The SmolLM2-shaped text tower of ``dinov3-smollm2-tiny`` (a ``LlamaForCausalLM``) pretrained as
SmolLM2 is: on text alone, next-token prediction, no images.

The text: the phrases that name kinds of objects and places and every task prompt
(:func:`tvfdit.pretrain.text.corpus`). Every ``heldout_every``-th text is held out; the probe is the
mean next-token loss on them (nats per token), random weights against trained. The tokenizer is a
byte-level BPE trained on the training texts, written as SmolLM2's files (no special tokens added,
``<|endoftext|>`` as BOS, EOS and pad).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from tvfdit.config import ConfigError, SmolLM2Config


@dataclass(frozen=True)
class LanguagePretrainConfig:
    """``steps`` AdamW steps of ``batch_size`` texts (each its tokens then EOS, at most ``max_tokens``)."""

    steps: int = 150
    batch_size: int = 16
    lr: float = 2e-3
    weight_decay: float = 0.05
    warmup: int = 30
    max_tokens: int = 48
    heldout_every: int = 10
    episode_seeds: int = 20  # per-episode prompts of this many pretraining seeds join the text
    seed: int = 0

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch_size < 1 or self.max_tokens < 2:
            raise ConfigError(
                f"LanguagePretrainConfig: steps={self.steps}, batch_size={self.batch_size} must be >= 1 and "
                f"max_tokens={self.max_tokens} >= 2"
            )
        if self.heldout_every < 2:
            raise ConfigError(f"LanguagePretrainConfig.heldout_every={self.heldout_every} must be >= 2")

    def to_dict(self) -> dict:
        return asdict(self)


def split_texts(texts: list[str], every: int) -> tuple[list[str], list[str]]:
    """``(training texts, held-out texts)``: every ``every``-th text (from the last) is held out."""
    held = [t for i, t in enumerate(texts) if i % every == every - 1]
    return [t for i, t in enumerate(texts) if i % every != every - 1], held


def build_language_model(cfg: SmolLM2Config, tokenizer, seed: int):
    """The preset's ``LlamaForCausalLM`` at random weights from ``seed``, with the tokenizer's ids."""
    from transformers import LlamaForCausalLM

    from tvfdit.encoders.smollm2 import llama_config

    if len(tokenizer) > cfg.vocab_size:
        raise ConfigError(f"the tokenizer has {len(tokenizer)} ids and the SmolLM2 tower {cfg.vocab_size}")
    hf = llama_config(cfg)
    hf.bos_token_id = hf.eos_token_id = hf.pad_token_id = tokenizer.eos_token_id
    torch.manual_seed(seed)
    return LlamaForCausalLM(hf)


def encode(tokenizer, texts: list[str], max_tokens: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Texts -> ``(input_ids (B, L), labels (B, L))``: each text's tokens then EOS, right-padded with
    EOS; labels -100 on the pads (L: the longest, at most ``max_tokens``)."""
    eos = int(tokenizer.eos_token_id)
    seqs = [[*tokenizer(t, add_special_tokens=False)["input_ids"][: max_tokens - 1], eos] for t in texts]
    n = max(len(s) for s in seqs)
    ids = torch.full((len(seqs), n), eos, dtype=torch.long)
    labels = torch.full((len(seqs), n), -100, dtype=torch.long)
    for i, s in enumerate(seqs):
        ids[i, : len(s)] = labels[i, : len(s)] = torch.tensor(s)
    return ids, labels


def next_token_loss(model, ids: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Mean next-token cross-entropy (fp32) over the labelled positions."""
    logits = model(input_ids=ids, attention_mask=(labels != -100).long()).logits.float()  # (B, L, V)
    return torch.nn.functional.cross_entropy(
        logits[:, :-1].reshape(-1, logits.shape[-1]), labels[:, 1:].reshape(-1), ignore_index=-100
    )


@torch.no_grad()
def heldout_loss(model, tokenizer, texts: list[str], max_tokens: int) -> float:
    """Nats per predicted token on ``texts``."""
    ids, labels = encode(tokenizer, texts, max_tokens)
    return round(float(next_token_loss(model.eval(), ids, labels)), 4)


def pretrain_language(lm: SmolLM2Config, cfg: LanguagePretrainConfig, texts: list[str], tokenizer,
                      progress: bool = True, log=print):  # fmt: skip
    """Train the LM on ``texts``; returns it in eval mode and the loss history."""
    from tqdm.auto import tqdm

    from tvfdit.pretrain.vision import adamw_warmup_cosine, optimizer_step

    model = build_language_model(lm, tokenizer, cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    params = list(model.parameters())
    opt, sched = adamw_warmup_cosine(params, cfg)
    model.train()
    history, start = [], time.perf_counter()
    bar = tqdm(range(cfg.steps), desc="pretrain smollm2", unit="step", disable=not progress)
    for step in bar:
        batch = [texts[i] for i in rng.integers(0, len(texts), cfg.batch_size)]
        loss = next_token_loss(model, *encode(tokenizer, batch, cfg.max_tokens))
        optimizer_step(loss, params, opt, sched)
        if step % 50 == 0 or step == cfg.steps - 1:
            history.append(
                {"step": step, "loss": loss.item(), "seconds": round(time.perf_counter() - start, 1)}
            )
            bar.set_postfix(loss=f"{loss.item():.3f}")
    bar.close()
    log(f"pretrain smollm2: loss {history[0]['loss']:.3f} -> {history[-1]['loss']:.3f} in {cfg.steps} steps")
    model.eval().requires_grad_(False)
    return model, history


def save_language_model(model, tokenizer, folder: Path) -> Path:
    """A transformers ``LlamaForCausalLM`` folder (``config.json``, ``model.safetensors``,
    ``generation_config.json``) with the tokenizer's ``tokenizer.json`` / ``tokenizer_config.json``."""
    from tvfdit.pretrain.text import save_tokenizer

    folder.mkdir(parents=True, exist_ok=True)
    model.save_pretrained(str(folder), safe_serialization=True)
    save_tokenizer(tokenizer, folder)
    return folder
