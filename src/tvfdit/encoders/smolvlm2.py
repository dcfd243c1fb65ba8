"""SmolVLM2 (``SmolVLMForConditionalGeneration``) as the whole VL encoder (baseline i).

All images of an observation (T frames x C cameras) and the prompt go through the VLM in one sequence;
its last hidden states are the condition tokens (projected to the expert's width by the policy). Each
image is a single global tile (no image splitting): ``<fake><global-img><image> x S <fake>``.
"""

from __future__ import annotations

from pathlib import Path

import torch

from tvfdit.config import SmolVLM2Config
from tvfdit.encoders.frozen import FrozenModule
from tvfdit.encoders.hub import resolve_pretrained
from tvfdit.encoders.preprocess import (
    SMOLVLM2_PROCESSOR,
    read_processor_config,
    smolvlm_transform,
    write_processor_config,
)
from tvfdit.encoders.tokenizer import ByteTokenizer, HFTokenizer

FAKE_TOKEN, GLOBAL_TOKEN, IMAGE_TOKEN = "<fake_token_around_image>", "<global-img>", "<image>"


def smolvlm_config(cfg: SmolVLM2Config):
    from transformers import SmolVLMConfig

    return SmolVLMConfig(
        text_config={
            "hidden_size": cfg.text_width,
            "intermediate_size": cfg.text_ffn,
            "num_hidden_layers": cfg.text_layers,
            "num_attention_heads": cfg.text_heads,
            "num_key_value_heads": cfg.text_kv_heads,
            "vocab_size": cfg.vocab_size,
            "max_position_embeddings": 8192,
            "rope_theta": 100000.0,
            "rms_norm_eps": 1e-5,
            "tie_word_embeddings": False,
        },
        vision_config={
            "hidden_size": cfg.vision_width,
            "intermediate_size": cfg.vision_ffn,
            "num_hidden_layers": cfg.vision_layers,
            "num_attention_heads": cfg.vision_heads,
            "patch_size": cfg.patch_size,
            "image_size": cfg.image_size,
        },
        scale_factor=cfg.scale_factor,
        image_token_id=cfg.image_token_id,
    )


class SmolVLM2Encoder(FrozenModule):
    """(B, M, 3, H, W) uint8 images + B prompts -> (B, M * (S + 3) + L, 576) last hidden states."""

    def __init__(self, cfg: SmolVLM2Config, weights: str = "random", saved: Path | None = None) -> None:
        super().__init__()
        from transformers import SmolVLMConfig, SmolVLMForConditionalGeneration

        tok, files = None, saved
        if saved is not None:
            self.model = SmolVLMForConditionalGeneration(SmolVLMConfig.from_pretrained(str(saved)))
            if (saved / "tokenizer_config.json").exists():
                tok = HFTokenizer.from_dir(saved, cfg.text_length)
        elif weights == "pretrained":
            local = files = resolve_pretrained(cfg.hub_id, component="SmolVLM2")
            self.model = SmolVLMForConditionalGeneration.from_pretrained(str(local))
            tok = HFTokenizer.from_dir(local, cfg.text_length)
        else:
            self.model = SmolVLMForConditionalGeneration(smolvlm_config(cfg))
        self.cfg = cfg
        mc = self.model.config
        self.image_size = int(mc.vision_config.image_size)
        grid = self.image_size // int(mc.vision_config.patch_size)
        self.tokens_per_image = grid * grid // (int(mc.scale_factor) ** 2)
        # the checkpoint's SmolVLMImageProcessor with one global tile: lanczos, the longer edge to 2048,
        # then squashed to 512 x 512, mean = std = 0.5 (a 224 px camera image is upscaled)
        self.processor_config, source = read_processor_config(files, SMOLVLM2_PROCESSOR)
        self.transform = smolvlm_transform(self.processor_config, self.image_size, source)
        self.image_token_id = int(mc.image_token_id)
        if isinstance(tok, HFTokenizer):
            self.fake_id, self.global_id = tok.token_id(FAKE_TOKEN), tok.token_id(GLOBAL_TOKEN)
            if tok.token_id(IMAGE_TOKEN) != self.image_token_id:
                raise ValueError("SmolVLM2: tokenizer's <image> id does not match the model's image_token_id")
        else:  # random weights: any two distinct ids outside the byte range serve as markers
            self.fake_id, self.global_id = self.image_token_id - 1, self.image_token_id - 2
        self.tokenizer = tok or ByteTokenizer(cfg.text_length)
        self.out_dim = int(mc.text_config.hidden_size)
        self.freeze()

    def _input_ids(self, n_images: int, prompts: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        image_part = [
            self.fake_id,
            self.global_id,
            *([self.image_token_id] * self.tokens_per_image),
            self.fake_id,
        ]
        text = self.tokenizer(prompts)
        prefix = torch.tensor(image_part * n_images, dtype=torch.long).expand(len(prompts), -1)
        ids = torch.cat([prefix, text["input_ids"]], dim=1)
        mask = torch.cat([torch.ones_like(prefix), text["attention_mask"]], dim=1)
        return ids, mask

    @torch.no_grad()
    def forward(self, images: torch.Tensor, prompts: list[str]) -> torch.Tensor:
        b, m = images.shape[:2]
        s = self.image_size
        pixels = self.transform(images.flatten(0, 1)).to(self.dtype).view(b, m, 3, s, s)
        ids, mask = self._input_ids(m, prompts)
        out = self.model.model(
            input_ids=ids.to(self.device), attention_mask=mask.to(self.device), pixel_values=pixels
        )
        return out.last_hidden_state  # (B, M*(S+3) + L, D)

    def save_extras(self, path: Path) -> None:
        self.model.config.save_pretrained(str(path))
        write_processor_config(path, self.processor_config)
        if isinstance(self.tokenizer, HFTokenizer):
            self.tokenizer.save(path)
