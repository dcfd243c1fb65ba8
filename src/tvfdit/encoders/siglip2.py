"""SigLIP2 through transformers ``SiglipModel``: vision ``last_hidden_state`` and the text tower.

``google/siglip2-base-patch16-224`` is a fixed-resolution SigLIP-class checkpoint (``Siglip2Model`` is
only for the NaFlex variants), so it loads into ``SiglipModel``.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

import torch

from tvfdit.config import Siglip2Config
from tvfdit.encoders.frozen import FrozenModule
from tvfdit.encoders.hub import resolve_pretrained
from tvfdit.encoders.preprocess import SIGLIP2_PROCESSOR, read_processor_config, siglip_transform
from tvfdit.encoders.tokenizer import ByteTokenizer, HFTokenizer, TextConvention

# SigLIP2's text conventions where its tokenizer files are silent: the model card says it was trained on
# lowercased text; the Gemma vocabulary pads with <pad> = 0 on the right (google/siglip2-base-patch16-224
# tokenizer.json: "padding": {"strategy": {"Fixed": 64}, "direction": "Right", "pad_id": 0}); no BOS and
# EOS appended come from the tokenizer's own files (tokenizer_config.json add_bos_token / add_eos_token).
SIGLIP2_TEXT = TextConvention(lowercase=True, padding_side="right", pad_id=0)


@contextlib.contextmanager
def quiet_transformers() -> Iterator[None]:
    """transformers logging at error level inside the block: a saved ``SiglipConfig`` is diffed
    against (saving) or built over (loading) a default ``SiglipTextConfig``, whose token ids lie
    outside its own default vocabulary, and transformers warns about that default, not our config."""
    from transformers.utils import logging as hf_logging

    level = hf_logging.get_verbosity()
    hf_logging.set_verbosity_error()
    try:
        yield
    finally:
        hf_logging.set_verbosity(level)


def _saved_config(saved: Path):
    from transformers import SiglipConfig

    with quiet_transformers():
        return SiglipConfig.from_pretrained(str(saved))


def siglip_config(cfg: Siglip2Config):
    """The transformers ``SiglipConfig`` that ``cfg`` describes (for random weights)."""
    from transformers import SiglipConfig

    return SiglipConfig(
        text_config={
            "vocab_size": cfg.vocab_size,
            "hidden_size": cfg.text_width,
            "intermediate_size": cfg.text_ffn,
            "num_hidden_layers": cfg.text_layers,
            "num_attention_heads": cfg.text_heads,
            "max_position_embeddings": cfg.text_length,
            # the ids of ByteTokenizer, the tokenizer of random text towers
            "pad_token_id": ByteTokenizer.pad_id,
            "bos_token_id": None,
            "eos_token_id": ByteTokenizer.eos_id,
        },
        vision_config={
            "hidden_size": cfg.vision_width,
            "intermediate_size": cfg.vision_ffn,
            "num_hidden_layers": cfg.vision_layers,
            "num_attention_heads": cfg.vision_heads,
            "image_size": cfg.image_size,
            "patch_size": cfg.patch_size,
        },
    )


def load_siglip(cfg: Siglip2Config, weights: str, saved: Path | None = None):
    """``(SiglipModel, tokenizer, folder of its files or None)``: pretrained, random, or the skeleton of
    a saved policy checkpoint."""
    from transformers import SiglipModel

    files = saved
    if saved is not None:  # our checkpoint: architecture + tokenizer saved beside the weights
        model = SiglipModel(_saved_config(saved))
        tok = (
            HFTokenizer.from_dir(saved, cfg.text_length, SIGLIP2_TEXT)
            if (saved / "tokenizer_config.json").exists()
            else None
        )
    elif weights == "pretrained":
        local = files = resolve_pretrained(cfg.hub_id, component="SigLIP2")
        model = SiglipModel.from_pretrained(str(local))
        tok = HFTokenizer.from_dir(local, cfg.text_length, SIGLIP2_TEXT)
    else:
        model = SiglipModel(siglip_config(cfg))
        tok = None
    return model, tok or ByteTokenizer(cfg.text_length, lowercase=SIGLIP2_TEXT.lowercase), files


class Siglip2VisionEncoder(FrozenModule):
    """(N, 3, S, S) normalised pixels -> (N, P, 768): ``last_hidden_state`` before the pooling head.

    :attr:`transform` makes the pixels as the checkpoint's ``SiglipImageProcessor`` does (its
    ``preprocessor_config.json`` in ``files`` when there is one, else google/siglip2-base-patch16-224's):
    bilinear, squashed to S x S (the aspect ratio of a non-square camera is not kept), mean = std = 0.5.
    """

    def __init__(self, cfg: Siglip2Config, vision_model, hf_config, files: Path | None = None) -> None:
        super().__init__()
        self.cfg = cfg
        self.model = vision_model
        # The pooling head's output is not used (we take the tokens before it). Its weights stay, so the
        # parameter count and checkpoint keys match the hub model, but it is not run: on the CPU its
        # nn.MultiheadAttention expands the key/value weights per token and took 60% of the tower's time.
        if getattr(vision_model, "use_head", False):
            vision_model.use_head = False
        self.hf_config = hf_config
        self.out_dim = int(hf_config.vision_config.hidden_size)
        self.image_size = int(hf_config.vision_config.image_size)
        self.num_patches = (self.image_size // int(hf_config.vision_config.patch_size)) ** 2
        self.processor_config, source = read_processor_config(files, SIGLIP2_PROCESSOR)
        self.transform = siglip_transform(self.processor_config, self.image_size, source)
        self.freeze()

    @torch.no_grad()
    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        """(N, 3, S, S) from :attr:`transform` -> (N, P, D)."""
        return self.model(pixel_values=pixels.to(self.dtype)).last_hidden_state


class Siglip2TextEncoder(FrozenModule):
    """prompts -> (B, L, 768) text tower ``last_hidden_state``, padded to L = 64 (no attention mask, as
    SigLIP was trained)."""

    def __init__(self, cfg: Siglip2Config, text_model, hf_config, tokenizer) -> None:
        super().__init__()
        self.cfg = cfg
        self.model = text_model
        self.hf_config = hf_config
        self.tokenizer = tokenizer
        self.out_dim = int(hf_config.text_config.hidden_size)
        self.length = cfg.text_length
        self.freeze()

    @torch.no_grad()
    def forward(self, prompts: list[str]) -> torch.Tensor:
        ids = self.tokenizer(prompts)["input_ids"].to(self.device)
        return self.model(input_ids=ids).last_hidden_state  # (B, L, Dt)


def build_siglip2(cfg: Siglip2Config, weights: str, saved: Path | None = None, with_text: bool = True):
    """``(vision encoder or None, text encoder or None)`` as ``cfg.use_vision`` / ``cfg.use_text`` ask.

    ``with_text=False`` (deployment checkpoints with precomputed prompts) leaves the text tower out.
    """
    use_text = cfg.use_text and with_text
    if saved is not None and not use_text:  # skeleton of the vision tower alone: no 282M text tower
        from transformers import SiglipVisionModel

        hf_config = _saved_config(saved)
        model = SiglipVisionModel(hf_config.vision_config)
        vision_model = getattr(model, "vision_model", model)  # transformers 4 wraps the transformer
        return Siglip2VisionEncoder(cfg, vision_model, hf_config, saved), None
    model, tok, files = load_siglip(cfg, weights, saved)
    vision = Siglip2VisionEncoder(cfg, model.vision_model, model.config, files) if cfg.use_vision else None
    text = Siglip2TextEncoder(cfg, model.text_model, model.config, tok) if use_text else None
    return vision, text
