"""Tokenizers: the pretrained model's own (transformers) or, for random text towers only, bytes.

Both return ``input_ids`` (B, L) int64 and ``attention_mask`` (B, L) int64, padded/truncated to L.
"""

from __future__ import annotations

from pathlib import Path

import torch


class ByteTokenizer:
    """UTF-8 bytes as ids 3..258, EOS=1 appended, PAD=0 to ``max_length``. Works offline.

    Only for randomly initialised text towers: a pretrained tower needs its own tokenizer.
    """

    pad_id, eos_id, unk_id, offset = 0, 1, 2, 3
    vocab_size = 259

    def __init__(self, max_length: int) -> None:
        self.max_length = max_length

    def encode(self, text: str) -> list[int]:
        return [b + self.offset for b in text.encode("utf-8")]

    def __call__(self, prompts: list[str]) -> dict[str, torch.Tensor]:
        n = self.max_length
        ids = torch.full((len(prompts), n), self.pad_id, dtype=torch.long)
        mask = torch.zeros((len(prompts), n), dtype=torch.long)
        for i, p in enumerate(prompts):
            toks = [*self.encode(p)[: n - 1], self.eos_id]
            ids[i, : len(toks)] = torch.tensor(toks)
            mask[i, : len(toks)] = 1
        return {"input_ids": ids, "attention_mask": mask}


class HFTokenizer:
    """A transformers tokenizer, padded to ``max_length`` (SigLIP was trained with max_length padding)."""

    def __init__(self, tokenizer, max_length: int) -> None:
        self.tok = tokenizer
        self.max_length = max_length
        if self.tok.pad_token is None:  # causal LMs (SmolLM2) have none; pads are never attended to
            self.tok.pad_token = self.tok.eos_token

    @classmethod
    def from_dir(cls, path: str | Path, max_length: int) -> HFTokenizer:
        from transformers import AutoTokenizer

        return cls(AutoTokenizer.from_pretrained(str(path)), max_length)

    def save(self, path: str | Path) -> None:
        self.tok.save_pretrained(str(path))

    def encode(self, text: str) -> list[int]:
        return self.tok(text, add_special_tokens=False)["input_ids"]

    def token_id(self, token: str) -> int:
        return int(self.tok.convert_tokens_to_ids(token))

    def __call__(self, prompts: list[str]) -> dict[str, torch.Tensor]:
        out = self.tok(
            list(prompts),
            padding="max_length",
            truncation=True,
            max_length=self.max_length,
            return_tensors="pt",
        )
        return {"input_ids": out["input_ids"].long(), "attention_mask": out["attention_mask"].long()}
