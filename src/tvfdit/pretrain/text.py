"""The text of pretraining: phrases that name kinds of objects and places, the task prompts, and the
tokenizer trained on them (in the transformers files the real checkpoints ship).

A phrase names what a thing is or where a place is ("the brush", "the third hole of the rack", "a
tube"), drawn from the kinds a frame's pixels show (:mod:`tvfdit.pretrain.kinds`); never the role it
plays in an episode (which tube is the target, which hole this episode wants). The task prompts are
each task's general wording (:func:`tvfdit.sim.prompts.prompt_variants` without a seed): a prompt
that names one episode's choice is never paired with a frame.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from tvfdit.pretrain.kinds import KINDS
from tvfdit.sim.names import TASKS

_ORDINALS = ("first", "second", "third", "fourth", "fifth")


def _hole(k: int) -> tuple[str, ...]:
    o = _ORDINALS[k - 1]
    return (f"the {o} hole of the rack", f"the rack's {o} hole", f"hole {k} of the rack", f"the {o} hole")


# kind -> the phrases that name it (the first is the probe's); the background has none
PHRASES: dict[str, tuple[str, ...]] = {
    "table": ("the table", "the tabletop"),
    "arm": ("the robot arm", "an arm"),
    "gripper": ("the gripper", "a gripper", "the gripper fingers"),
    "cube": ("the cube", "the red cube", "a cube"),
    "peg": ("the peg", "the red peg"),
    "socket": ("the socket", "the blue socket"),
    "tube": ("the tube", "a tube", "the test tube"),
    "rack": ("the rack", "the tube rack"),
    **{f"rack hole {k}": _hole(k) for k in range(1, 6)},
    "tray": ("the tray", "the box"),
    "brush": ("the brush", "a brush"),
    "spoon": ("the spoon", "a spoon"),
    "bowl": ("the bowl", "the powder bowl"),
    "powder": ("the powder", "some powder"),
    "tube holder": ("the tube holder", "the holder"),
}
# words that would name a role an object plays in one episode, not what it is
ROLE_WORDS = ("target", "designated", "goal", "wanted", "correct", "wrong", "episode", "this one", "chosen")
MIN_REGION_PIXELS = 8  # a kind is named in a frame when it shows at least this many pixels


def named_kinds(kinds: np.ndarray, min_pixels: int = MIN_REGION_PIXELS) -> list[int]:
    """(S, S) uint8 kinds map -> the indices in :data:`KINDS` of the kinds it shows (background never)."""
    counts = np.bincount(kinds.reshape(-1), minlength=len(KINDS))
    return [k for k in range(1, len(KINDS)) if counts[k] >= min_pixels]


def frame_phrases(
    kinds: np.ndarray, rng: np.random.Generator, limit: int | None = None
) -> list[tuple[int, str]]:
    """``[(kind index, phrase), ...]``: one phrase, drawn by ``rng``, per kind the (S, S) kinds map
    shows (at most ``limit`` kinds, drawn without replacement). The phrase depends on the kind only."""
    present = named_kinds(kinds)
    if limit is not None and len(present) > limit:
        present = sorted(rng.choice(present, size=limit, replace=False).tolist())
    return [(k, str(rng.choice(PHRASES[KINDS[k]]))) for k in present]


def task_prompts(task: str) -> tuple[str, ...]:
    """The prompts that describe ``task`` in its general wording: concise and detailed (the
    irrelevant prompt (a) describes no task, so it is paired with no frame)."""
    from tvfdit.sim.prompts import prompt_variants

    v = prompt_variants(task)
    return (v["concise"], v["detailed"])


def corpus(tasks: tuple[str, ...] = TASKS, episode_seeds: range | None = None) -> list[str]:
    """Every text of pretraining, deduplicated in a fixed order: the phrases, every prompt variant
    of ``tasks`` and, for tasks whose prompts name a per-episode choice, those of ``episode_seeds``
    (pretraining seeds: text alone, never paired with a frame)."""
    from tvfdit.sim.prompts import per_episode, prompt_variants

    texts = [p for phrases in PHRASES.values() for p in phrases]
    for task in tasks:
        texts += prompt_variants(task).values()
        if per_episode(task) and episode_seeds is not None:
            for seed in episode_seeds:
                texts += prompt_variants(task, seed).values()
    return list(dict.fromkeys(texts))


# the special tokens of each tokenizer, at ids 0, 1, 2: SigLIP's Gemma-like (pad 0, EOS 1, as
# ByteTokenizer), SmolLM2's (<|endoftext|> 0 is BOS, EOS and pad alike)
SIGLIP_SPECIALS = ("<pad>", "</s>", "<unk>")
SMOLLM2_SPECIALS = ("<|endoftext|>", "<|im_start|>", "<|im_end|>")


def train_tokenizer(texts: list[str], vocab_size: int, style: str):
    """A byte-level BPE tokenizer trained on ``texts`` with at most ``vocab_size`` ids, as a
    transformers fast tokenizer. ``style``: ``siglip`` (lowercases, appends ``</s>``; pads with
    ``<pad>`` = 0) or ``smollm2`` (keeps case, adds no special tokens, as SmolLM2's base models)."""
    from tokenizers import Tokenizer, decoders, models, normalizers, pre_tokenizers, processors, trainers
    from transformers import PreTrainedTokenizerFast

    if style not in ("siglip", "smollm2"):
        raise ValueError(f"train_tokenizer style={style!r}: choose siglip or smollm2")
    specials = SIGLIP_SPECIALS if style == "siglip" else SMOLLM2_SPECIALS
    tok = Tokenizer(models.BPE())
    if style == "siglip":
        tok.normalizer = normalizers.Lowercase()
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size, special_tokens=list(specials), show_progress=False,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
    )  # fmt: skip
    tok.train_from_iterator(texts, trainer)
    if style == "siglip":
        tok.post_processor = processors.TemplateProcessing(single="$A </s>", special_tokens=[("</s>", 1)])
        return PreTrainedTokenizerFast(tokenizer_object=tok, pad_token="<pad>", eos_token="</s>",
                                       unk_token="<unk>", do_lower_case=True)  # fmt: skip
    return PreTrainedTokenizerFast(
        tokenizer_object=tok, bos_token=specials[0], eos_token=specials[0], unk_token=specials[0]
    )


def save_tokenizer(tokenizer, folder: Path) -> None:
    """``tokenizer.json`` + ``tokenizer_config.json``, as ``AutoTokenizer.from_pretrained`` reads them.
    The class is named ``PreTrainedTokenizerFast``, which transformers 4 and 5 both load (5 would
    write its own name for it, ``TokenizersBackend``, which 4 does not know)."""
    folder.mkdir(parents=True, exist_ok=True)
    tokenizer.save_pretrained(str(folder))
    path = folder / "tokenizer_config.json"
    config = json.loads(path.read_text())
    config.pop("backend", None)
    config["tokenizer_class"] = "PreTrainedTokenizerFast"
    path.write_text(json.dumps(config, indent=2))
