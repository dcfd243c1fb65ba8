"""Tokenizers: the pretrained model's own (transformers) or, for random text towers only, bytes.

Both turn prompts into ``input_ids`` (B, L) int64 and ``attention_mask`` (B, L) int64 with one
function, :meth:`__call__`: the text normalisation of the encoder (SigLIP2: lowercase), the special
tokens the tokenizer's own files add (SigLIP2's Gemma vocabulary: no BOS, EOS appended), truncation
that keeps them, and padding to L on the side and with the id the files name (SigLIP2: right, 0).
Every prompt the policy sees (training, the feature cache, a deployment checkpoint's prompt table)
goes through it. :meth:`signature` describes it for the feature cache's fingerprint.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch

from tvfdit.config import ConfigError

# A prompt whose ids change with any change of the text function (case, special tokens, truncation,
# padding): the fingerprint hashes its ids.
PROBE_PROMPTS = ("Pick UP the Red Tube, then SCRUB it!", "x " * 80)
CONVENTIONS_FILE = "tvfdit_text.json"  # the conventions a checkpoint was trained with, beside its tokenizer


@dataclass(frozen=True)
class TextConvention:
    """How prompts become ids, beyond the vocabulary: ``lowercase`` before tokenising, ``chat``
    (wrap the prompt as a user turn of the tokenizer's chat template), padding side and id."""

    lowercase: bool = False
    chat: bool = False
    padding_side: str = "right"
    pad_id: int = 0

    def __post_init__(self) -> None:
        if self.padding_side not in ("right", "left"):
            raise ConfigError(f"TextConvention.padding_side={self.padding_side!r} must be 'right' or 'left'")


def _pad(seqs: list[list[int]], length: int, conv: TextConvention) -> dict[str, torch.Tensor]:
    ids = torch.full((len(seqs), length), conv.pad_id, dtype=torch.long)
    mask = torch.zeros((len(seqs), length), dtype=torch.long)
    for i, seq in enumerate(seqs):
        n = len(seq)
        span = slice(0, n) if conv.padding_side == "right" else slice(length - n, length)
        ids[i, span] = torch.tensor(seq, dtype=torch.long)
        mask[i, span] = 1
    return {"input_ids": ids, "attention_mask": mask}


class _Signed:
    """Shared by both tokenizers: what the feature cache's fingerprint records of the text function."""

    max_length: int
    convention: TextConvention

    def __call__(self, prompts: list[str]) -> dict[str, torch.Tensor]:
        raise NotImplementedError

    def signature(self) -> dict[str, Any]:
        ids = self(list(PROBE_PROMPTS))
        h = hashlib.sha256(ids["input_ids"].numpy().tobytes() + ids["attention_mask"].numpy().tobytes())
        return {
            "tokenizer": type(self).__name__,
            "length": self.max_length,
            **asdict(self.convention),
            "probe_sha256": h.hexdigest()[:16],
        }


class ByteTokenizer(_Signed):
    """UTF-8 bytes as ids 3..258, EOS=1 appended, PAD=0 to ``max_length``, no BOS (the Gemma
    conventions of SigLIP2). Works offline.

    Only for randomly initialised text towers: a pretrained tower needs its own tokenizer.
    """

    pad_id, eos_id, unk_id, offset = 0, 1, 2, 3
    vocab_size = 259

    def __init__(self, max_length: int, lowercase: bool = False) -> None:
        self.max_length = max_length
        self.convention = TextConvention(lowercase=lowercase, pad_id=self.pad_id)

    def encode(self, text: str) -> list[int]:
        return [b + self.offset for b in text.encode("utf-8")]

    def __call__(self, prompts: list[str]) -> dict[str, torch.Tensor]:
        n = self.max_length
        texts = [p.lower() if self.convention.lowercase else p for p in prompts]
        return _pad([[*self.encode(p)[: n - 1], self.eos_id] for p in texts], n, self.convention)


def _read_json(path: Path) -> dict[str, Any]:
    return json.loads(path.read_text()) if path.is_file() else {}


def conventions_from_files(folder: Path, reference: TextConvention, max_length: int) -> TextConvention:
    """The text conventions the tokenizer files in ``folder`` state, the ``reference`` where they are
    silent. A checkpoint's own ``tvfdit_text.json`` (what it was trained with) wins over both.

    Raises :class:`ConfigError` when ``tokenizer.json`` pads to a fixed length other than ``max_length``.
    """
    saved = _read_json(folder / CONVENTIONS_FILE)
    if saved:
        return TextConvention(**saved)
    tok_json, tok_cfg = _read_json(folder / "tokenizer.json"), _read_json(folder / "tokenizer_config.json")
    padding = tok_json.get("padding") or {}
    fixed = (
        (padding.get("strategy") or {}).get("Fixed") if isinstance(padding.get("strategy"), dict) else None
    )
    if fixed is not None and int(fixed) != max_length:
        raise ConfigError(
            f"{folder / 'tokenizer.json'} pads to {fixed} tokens but the text tower's text_length is "
            f"{max_length}; set the encoder config's text_length={fixed}"
        )
    side = padding.get("direction") or tok_cfg.get("padding_side") or reference.padding_side
    pad_id = padding.get("pad_id")
    lower = tok_cfg.get("do_lower_case", reference.lowercase)
    return TextConvention(
        lowercase=bool(lower),
        chat=reference.chat
        and bool(tok_cfg.get("chat_template") or (folder / "chat_template.jinja").is_file()),
        padding_side=str(side).lower(),
        pad_id=int(pad_id) if pad_id is not None else -1,  # -1: the tokenizer's pad token, resolved below
    )


class HFTokenizer(_Signed):
    """A transformers tokenizer with the conventions of its files, padded to ``max_length`` (SigLIP
    was trained with max_length padding, and the adapter takes a fixed number of text tokens)."""

    def __init__(self, tokenizer, max_length: int, convention: TextConvention | None = None) -> None:
        self.tok = tokenizer
        self.max_length = max_length
        conv = convention or TextConvention()
        if self.tok.pad_token is None:  # causal LMs (SmolLM2) have none; pads are never attended to
            self.tok.pad_token = self.tok.eos_token
        if conv.pad_id < 0:
            conv = TextConvention(conv.lowercase, conv.chat, conv.padding_side, int(self.tok.pad_token_id))
        self.convention = conv

    @classmethod
    def from_dir(
        cls, path: str | Path, max_length: int, reference: TextConvention | None = None
    ) -> HFTokenizer:
        """The tokenizer saved in ``path``; ``reference`` holds the encoder's documented conventions
        for whatever the files leave unsaid."""
        from transformers import AutoTokenizer

        conv = conventions_from_files(Path(path), reference or TextConvention(pad_id=-1), max_length)
        return cls(AutoTokenizer.from_pretrained(str(path)), max_length, conv)

    def save(self, path: str | Path) -> None:
        self.tok.save_pretrained(str(path))
        (Path(path) / CONVENTIONS_FILE).write_text(json.dumps(asdict(self.convention), indent=2))

    def encode(self, text: str) -> list[int]:
        return self.tok(text, add_special_tokens=False)["input_ids"]

    def token_id(self, token: str) -> int:
        return int(self.tok.convert_tokens_to_ids(token))

    def text(self, prompt: str) -> str:
        """The prompt as the encoder was trained to read it."""
        p = prompt.lower() if self.convention.lowercase else prompt
        if self.convention.chat:
            return self.tok.apply_chat_template([{"role": "user", "content": p}], tokenize=False)
        return p

    def __call__(self, prompts: list[str]) -> dict[str, torch.Tensor]:
        # special tokens as the files say; truncation keeps them (as tokenizers' own truncation does)
        enc = self.tok(
            [self.text(p) for p in prompts],
            add_special_tokens=not self.convention.chat,  # a chat template writes its own
            truncation=True,
            max_length=self.max_length,
            padding=False,
        )
        return _pad([list(s) for s in enc["input_ids"]], self.max_length, self.convention)
