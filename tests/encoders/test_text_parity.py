"""Our token ids equal a reference tokenizer saved with SigLIP2's conventions (Gemma vocabulary: no BOS,
EOS appended, right padding with id 0 to 64, lowercased text), and follow the files where they differ."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from tokenizers import Tokenizer, decoders, models, normalizers, pre_tokenizers, processors, trainers

from tvfdit.config import ConfigError
from tvfdit.encoders import ByteTokenizer, HFTokenizer
from tvfdit.encoders.siglip2 import SIGLIP2_TEXT
from tvfdit.encoders.smollm2 import smollm2_convention

PROMPTS = [
    "Take the tube with LEFT hand and scrub with the brush in your right hand.",
    "brush the tube.",
    "Put Powder into a Tube. " * 20,  # longer than 64 tokens: truncated, EOS kept
]
SPECIALS = ["<pad>", "<eos>", "<bos>", "<unk>"]  # Gemma's ids 0, 1, 2, 3


def _gemma_like(
    path: Path, *, eos: bool = True, direction: str = "Right", config: dict | None = None
) -> Path:
    """A small BPE tokenizer saved as google/siglip2-base-patch16-224 ships its own: Gemma's special
    ids, "▁" for spaces, the post-processor appending <eos>, padding Fixed 64 on the right with 0."""
    tk = Tokenizer(models.BPE(unk_token="<unk>", byte_fallback=False))
    tk.normalizer = normalizers.Replace(" ", "▁")
    tk.pre_tokenizer = pre_tokenizers.Split("▁", behavior="merged_with_previous")
    tk.decoder = decoders.Replace("▁", " ")
    corpus = [p.lower() for p in PROMPTS] + PROMPTS + ["Pick UP the Red Tube, then SCRUB it!"]
    tk.train_from_iterator(corpus, trainers.BpeTrainer(vocab_size=300, special_tokens=SPECIALS))
    if eos:
        tk.post_processor = processors.TemplateProcessing(single="$A <eos>", special_tokens=[("<eos>", 1)])
    tk.enable_truncation(64)
    tk.enable_padding(direction=direction.lower(), pad_id=0, pad_token="<pad>", length=64)
    path.mkdir()
    tk.save(str(path / "tokenizer.json"))
    cfg = {
        "tokenizer_class": "GemmaTokenizer",
        "add_bos_token": False,
        "add_eos_token": eos,
        "bos_token": "<bos>",
        "eos_token": "<eos>",
        "pad_token": "<pad>",
        "unk_token": "<unk>",
        "model_max_length": 64,
        **(config or {}),
    }
    (path / "tokenizer_config.json").write_text(json.dumps(cfg))
    return path


def _reference_ids(path: Path, prompts: list[str], lowercase: bool = True) -> list[list[int]]:
    """The `tokenizers` library on the saved file itself: its truncation, post-processor and padding."""
    tk = Tokenizer.from_file(str(path / "tokenizer.json"))
    return [e.ids for e in tk.encode_batch([p.lower() if lowercase else p for p in prompts])]


def test_siglip2_ids_equal_the_reference_tokenizer(tmp_path):
    path = _gemma_like(tmp_path / "siglip2")
    ours = HFTokenizer.from_dir(path, 64, SIGLIP2_TEXT)
    out = ours(PROMPTS)
    assert out["input_ids"].tolist() == _reference_ids(path, PROMPTS)
    ids = out["input_ids"][1].tolist()
    n = int(out["attention_mask"][1].sum())
    assert 2 not in ids and ids[n - 1] == 1 and ids[n:] == [0] * (64 - n)  # no BOS, EOS, right pads 0
    assert out["input_ids"][2, -1] == 1 and out["attention_mask"][2].all()  # truncated: EOS kept
    assert out["input_ids"][0].tolist() == ours([PROMPTS[0].lower()])["input_ids"][0].tolist()


def test_saved_checkpoint_keeps_the_conventions(tmp_path):
    ours = HFTokenizer.from_dir(_gemma_like(tmp_path / "siglip2"), 64, SIGLIP2_TEXT)
    ours.save(tmp_path / "ckpt")
    again = HFTokenizer.from_dir(tmp_path / "ckpt", 64)  # no reference given: the saved file says it
    assert again.convention == ours.convention
    assert again(PROMPTS)["input_ids"].tolist() == ours(PROMPTS)["input_ids"].tolist()


def test_files_win_where_they_say_otherwise(tmp_path):
    path = _gemma_like(tmp_path / "other", eos=False, direction="Left", config={"do_lower_case": False})
    ours = HFTokenizer.from_dir(path, 64, SIGLIP2_TEXT)
    assert not ours.convention.lowercase and ours.convention.padding_side == "left"
    assert ours(PROMPTS)["input_ids"].tolist() == _reference_ids(path, PROMPTS, lowercase=False)


def test_fixed_padding_length_must_match_the_tower(tmp_path):
    with pytest.raises(ConfigError, match="text_length=64"):
        HFTokenizer.from_dir(_gemma_like(tmp_path / "siglip2"), 32, SIGLIP2_TEXT)


def test_random_siglip2_tower_lowercases_too():
    tok = ByteTokenizer(16, lowercase=SIGLIP2_TEXT.lowercase)
    assert tok(["Pick UP"])["input_ids"].tolist() == tok(["pick up"])["input_ids"].tolist()
    assert tok.signature() != ByteTokenizer(16).signature()  # the function is in the fingerprint


def test_smollm2_base_is_plain_text_and_instruct_is_chat():
    assert not smollm2_convention("HuggingFaceTB/SmolLM2-135M").chat
    assert smollm2_convention("HuggingFaceTB/SmolLM2-135M-Instruct").chat
    assert not smollm2_convention("HuggingFaceTB/SmolLM2-135M").lowercase
