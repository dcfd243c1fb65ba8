"""``smolvlm2-tiny``'s vision tower pretrained with the ViT's dense objective (:mod:`tvfdit.pretrain.vision`).

The tower is the SigLIP-shaped ``SmolVLMVisionTransformer`` inside the preset's
``SmolVLMForConditionalGeneration``; it sees the frames through SmolVLM2's own image transform (the
112 px frames upsampled to its 192 px tile, once per frame: :func:`tile_frames`; crops and jitter
then act on the tile), and its patch tokens (``last_hidden_state``, 16 px patches of the tile)
predict the kinds and depth of the frame's labels resized to the tile.

SmolVLM2's loading path (``SmolVLMForConditionalGeneration.from_pretrained``) takes a whole model, so
the folder holds the whole model: the pretrained vision tower and the rest (connector, decoder) at
random weights, with a tokenizer trained on our text that holds SmolVLM2's image tokens (the config's
``image_token_id`` is its ``<image>``) and ``preprocessor_config.json``. The manifest says so.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from tvfdit.config import SmolVLM2Config
from tvfdit.pretrain.vision import VisionPretrainConfig, train_dense


def build_smolvlm(cfg: SmolVLM2Config, seed: int, texts: list[str]):
    """``(SmolVLMForConditionalGeneration at random weights from seed, tokenizer)``: the preset's
    architecture, its ``image_token_id`` and special ids those of the tokenizer trained on ``texts``."""
    from transformers import SmolVLMForConditionalGeneration

    from tvfdit.encoders.smolvlm2 import FAKE_TOKEN, GLOBAL_TOKEN, IMAGE_TOKEN, smolvlm_config
    from tvfdit.pretrain.text import train_tokenizer

    tok = train_tokenizer(texts, cfg.vocab_size - 3, "smollm2")
    tok.add_special_tokens({"additional_special_tokens": [FAKE_TOKEN, GLOBAL_TOKEN, IMAGE_TOKEN]})
    hf = smolvlm_config(cfg)
    hf.image_token_id = int(tok.convert_tokens_to_ids(IMAGE_TOKEN))
    eos = int(tok.eos_token_id)
    hf.text_config.bos_token_id = hf.text_config.eos_token_id = hf.text_config.pad_token_id = eos
    torch.manual_seed(seed)
    return SmolVLMForConditionalGeneration(hf), tok


def processor_config(size: int) -> dict:
    """SmolVLM2's image processor at a ``size`` px tile (the longer edge first to 4 x size, as the
    checkpoint's 2048 for 512)."""
    from tvfdit.encoders.preprocess import SMOLVLM2_PROCESSOR

    return {
        **SMOLVLM2_PROCESSOR,
        "size": {"longest_edge": 4 * size},
        "max_image_size": {"longest_edge": size},
    }


def vision_of(model):
    """The vision tower inside the model (transformers 4 and 5 alike)."""
    return model.model.vision_model


@torch.no_grad()
def tile_frames(cfg: SmolVLM2Config, frames: dict[str, np.ndarray], batch: int = 32) -> dict[str, np.ndarray]:
    """The frames as SmolVLM2's transform makes its tile, before normalising: ``rgb`` uint8 (F, T, T, 3)
    (exactly the transform's resized pixels: they lie on the uint8 grid), ``kinds`` and ``depth``
    resized to T by nearest neighbour; the other keys as they are. The transform (the longer edge to
    4 x T, then T) is the costly part, so it runs once per frame, not once per training step."""
    from tvfdit.encoders.preprocess import smolvlm_transform
    from tvfdit.pretrain.vision import resize_labels

    t = cfg.image_size
    transform = smolvlm_transform(processor_config(t), t)
    mean, std = torch.tensor(transform.mean).view(1, 3, 1, 1), torch.tensor(transform.std).view(1, 3, 1, 1)
    rgb = []
    for i in range(0, len(frames["rgb"]), batch):
        x = transform(torch.from_numpy(frames["rgb"][i : i + batch]).permute(0, 3, 1, 2))
        rgb.append(((x * std + mean) * 255).round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).numpy())
    kinds = resize_labels(torch.from_numpy(frames["kinds"]), t).numpy()
    depth = resize_labels(torch.from_numpy(frames["depth"].astype(np.int32)), t).numpy().astype(np.uint16)
    return {**frames, "rgb": np.concatenate(rgb), "kinds": kinds, "depth": depth}


def _normalise(transform, x: torch.Tensor) -> torch.Tensor:
    """uint8 (B, 3, T, T) tile pixels -> the transform's output (its normalisation alone)."""
    from tvfdit.encoders.preprocess import normalize_image

    return normalize_image(x.float().div_(255.0), transform.mean, transform.std)


def pretrain_smolvlm_vision(cfg: SmolVLM2Config, train: VisionPretrainConfig, tiles: dict[str, np.ndarray],
                            texts: list[str], progress: bool = True, log=print):  # fmt: skip
    """Build the model (:func:`build_smolvlm`) and train its vision tower with the dense objective on
    ``tiles`` (:func:`tile_frames`; crops and jitter at the tile); returns ``(model, tokenizer, loss
    history)``, the model frozen in eval mode."""
    from tvfdit.encoders.preprocess import smolvlm_transform

    model, tok = build_smolvlm(cfg, train.seed, texts)
    vision = vision_of(model)
    transform = smolvlm_transform(processor_config(cfg.image_size), cfg.image_size)

    def tokens_of(x: torch.Tensor) -> torch.Tensor:  # uint8 (B, 3, T, T) -> (B, P, D)
        return vision(pixel_values=_normalise(transform, x)).last_hidden_state

    vision.requires_grad_(True)
    history = train_dense(vision, tokens_of, cfg.vision_width, cfg.image_size, train, tiles, "smolvlm2 vision",
                          progress, log)  # fmt: skip
    model.eval().requires_grad_(False)
    return model, tok, history


@torch.no_grad()
def smolvlm_patch_tokens(model, tiles: np.ndarray, batch: int = 64) -> np.ndarray:
    """uint8 (F, T, T, 3) tiles (:func:`tile_frames`) -> float32 (F, P, D): the vision tower's patch tokens."""
    from tvfdit.encoders.preprocess import smolvlm_transform

    t = int(model.config.vision_config.image_size)
    transform = smolvlm_transform(processor_config(t), t)
    vision = vision_of(model)
    out = []
    for i in range(0, len(tiles), batch):
        x = torch.from_numpy(tiles[i : i + batch]).permute(0, 3, 1, 2)
        out.append(vision(pixel_values=_normalise(transform, x)).last_hidden_state.float().numpy())
    return np.concatenate(out)


def save_smolvlm(model, tokenizer, folder: Path) -> Path:
    """The whole ``SmolVLMForConditionalGeneration`` folder (``save_pretrained``) with the tokenizer
    files and ``preprocessor_config.json``."""
    from tvfdit.encoders.preprocess import write_processor_config
    from tvfdit.pretrain.text import save_tokenizer

    folder.mkdir(parents=True, exist_ok=True)
    model.save_pretrained(str(folder), safe_serialization=True)
    save_tokenizer(tokenizer, folder)
    write_processor_config(folder, processor_config(int(model.config.vision_config.image_size)))
    return folder
