"""The SigLIP2-shaped pair (transformers ``SiglipModel``) trained with SigLIP's sigmoid image-text loss.

Two kinds of pairs per batch, each scored with the same sigmoid loss and the model's own
``logit_scale`` / ``logit_bias``:

- frame and task prompt: the vision tower's pooled embedding (its attention-pooling head) against
  the prompts of every task in the batch; positive where the frame is of the prompt's task;
- region and phrase: the vision tower's ``last_hidden_state`` patch tokens averaged with the weights
  of one kind's share of each patch (from the frame's kinds map) against a phrase that names that
  kind (:mod:`tvfdit.pretrain.text`); positive where region and phrase are of the same kind. The
  text's pooled embedding is so pulled towards the patch tokens of what it names.

The model is the exact class and architecture the preset builds (:func:`tvfdit.encoders.siglip2.
siglip_config`) with the special-token ids of the tokenizer trained here; it sees pixels through
the encoder's own transform and text through its own :class:`~tvfdit.encoders.tokenizer.HFTokenizer`.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from tvfdit.config import ConfigError, Siglip2Config
from tvfdit.pretrain.kinds import KINDS
from tvfdit.pretrain.text import PHRASES, frame_phrases, named_kinds, task_prompts


@dataclass(frozen=True)
class SiglipPretrainConfig:
    """``steps`` AdamW steps of ``batch_size`` frames, each with up to ``regions`` named regions.

    ``crop`` / ``jitter``: the augmentation of :func:`tvfdit.pretrain.vision.augment`. SigLIP's
    initial ``logit_scale`` = log 10 and ``logit_bias`` = -10 (the paper's)."""

    steps: int = 300
    batch_size: int = 32
    regions: int = 4
    lr: float = 1e-3
    weight_decay: float = 0.05
    warmup: int = 40
    crop: float = 0.85
    jitter: float = 0.2
    vocab_size: int = 1024
    seed: int = 0

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch_size < 2 or self.regions < 1:
            raise ConfigError(
                f"SiglipPretrainConfig: steps={self.steps} must be >= 1, batch_size={self.batch_size} >= 2 "
                f"and regions={self.regions} >= 1"
            )
        if not 0.5 <= self.crop <= 1.0 or not 0.0 <= self.jitter < 1.0:
            raise ConfigError("SiglipPretrainConfig: crop must be in [0.5, 1] and jitter in [0, 1)")

    def to_dict(self) -> dict:
        return asdict(self)


def sigmoid_loss(img: torch.Tensor, txt: torch.Tensor, positive: torch.Tensor, logit_scale: torch.Tensor,
                 logit_bias: torch.Tensor) -> torch.Tensor:  # fmt: skip
    """SigLIP's loss (fp32): ``-1/N sum_ij log sigmoid(z_ij (exp(scale) <x_i, y_j> + bias))`` with
    x, y the L2-normalised (N, D) image and (M, D) text embeddings and z_ij = +1 where
    ``positive`` (N, M) bool holds, else -1."""
    x, y = F.normalize(img.float(), dim=-1), F.normalize(txt.float(), dim=-1)
    logits = logit_scale.float().exp() * x @ y.T + logit_bias.float()  # (N, M)
    z = positive.float() * 2 - 1
    return -F.logsigmoid(z * logits).sum() / len(x)


def kind_shares(kinds: torch.Tensor, patch: int) -> torch.Tensor:
    """uint8 (B, S, S) kinds -> (B, K, P): each kind's share of each patch's pixels (row-major)."""
    onehot = F.one_hot(kinds.long(), len(KINDS)).permute(0, 3, 1, 2).float()  # (B, K, S, S)
    return F.avg_pool2d(onehot, patch).flatten(2)  # (B, K, P)


def pool_regions(
    tokens: torch.Tensor, shares: torch.Tensor, frame: torch.Tensor, kind: torch.Tensor
) -> torch.Tensor:
    """(B, P, D) patch tokens, (B, K, P) shares, (R,) frame and kind indices -> (R, D): each region's
    tokens averaged with the weights of its kind's share of each patch."""
    w = shares[frame, kind]  # (R, P)
    w = w / w.sum(-1, keepdim=True).clamp_min(1e-6)
    return torch.einsum("rp,rpd->rd", w, tokens[frame])


def build_siglip_model(cfg: Siglip2Config, tokenizer, seed: int):
    """The preset's ``SiglipModel`` at random weights from ``seed``, with the tokenizer's special ids."""
    from transformers import SiglipModel

    from tvfdit.encoders.siglip2 import quiet_transformers, siglip_config

    hf = siglip_config(cfg)
    if len(tokenizer) > cfg.vocab_size:
        raise ConfigError(
            f"the tokenizer has {len(tokenizer)} ids and the SigLIP2 text tower {cfg.vocab_size}"
        )
    hf.text_config.pad_token_id = tokenizer.pad_token_id
    hf.text_config.eos_token_id = tokenizer.eos_token_id
    torch.manual_seed(seed)
    with quiet_transformers():
        model = SiglipModel(hf)
    with torch.no_grad():
        model.logit_scale.fill_(math.log(10.0))
        model.logit_bias.fill_(-10.0)
    return model


def processor_config(size: int) -> dict:
    """The ``preprocessor_config.json`` of the pair: SigLIP2's image processor at ``size`` px."""
    from tvfdit.encoders.preprocess import SIGLIP2_PROCESSOR

    return {**SIGLIP2_PROCESSOR, "size": {"height": size, "width": size}}


def _batch_pairs(kinds: np.ndarray, regions: int, rng: np.random.Generator):
    """The batch's named regions: ``(frame indices (R,), kind indices (R,), phrases)``, one phrase per
    kind of up to ``regions`` kinds each frame shows."""
    frame, kind, phrases = [], [], []
    for i, k in enumerate(kinds):
        for ki, phrase in frame_phrases(k, rng, limit=regions):
            frame.append(i)
            kind.append(ki)
            phrases.append(phrase)
    return np.array(frame, np.int64), np.array(kind, np.int64), phrases


def siglip_step_loss(model, tokenizer, transform, rgb: torch.Tensor, kinds: torch.Tensor, tasks: np.ndarray,
                     task_names: tuple[str, ...], regions: int, rng: np.random.Generator):  # fmt: skip
    """One batch's loss: frames x every task's prompts plus regions x the batch's distinct phrases
    (both :func:`sigmoid_loss`; each text is one column, however many frames or regions it fits)."""
    frame, kind, phrases = _batch_pairs(kinds.numpy(), regions, rng)
    prompts = [(t, p) for t, name in enumerate(task_names) for p in task_prompts(name)]
    named = sorted(set(zip(kind.tolist(), phrases, strict=True)))  # distinct (kind, phrase)
    vis = model.vision_model(pixel_values=transform(rgb))
    tokens = vis.last_hidden_state  # (B, P, D)
    patch = rgb.shape[-1] // round(math.sqrt(tokens.shape[1]))
    texts = tokenizer([p for _, p in prompts] + [p for _, p in named])["input_ids"]  # no mask: SigLIP's way
    txt = model.text_model(input_ids=texts).pooler_output  # (T, D)
    t, prompt_task = torch.as_tensor(tasks), torch.tensor([ti for ti, _ in prompts])
    loss_frames = sigmoid_loss(vis.pooler_output, txt[: len(prompts)], t[:, None] == prompt_task[None, :],
                               model.logit_scale, model.logit_bias)  # fmt: skip
    parts = {"frames": float(loss_frames.detach())}
    loss = loss_frames
    if len(frame):
        fr, kd = torch.from_numpy(frame), torch.from_numpy(kind)
        region = pool_regions(tokens, kind_shares(kinds, patch), fr, kd)  # (R, D)
        phrase_kind = torch.tensor([k for k, _ in named])
        loss_regions = sigmoid_loss(region, txt[len(prompts) :], kd[:, None] == phrase_kind[None, :],
                                    model.logit_scale, model.logit_bias)  # fmt: skip
        loss = loss + loss_regions
        parts["regions"] = float(loss_regions.detach())
    return loss, parts


def pretrain_siglip(sig: Siglip2Config, cfg: SiglipPretrainConfig, frames: dict[str, np.ndarray],
                    task_names: tuple[str, ...], tokenizer, progress: bool = True, log=print):  # fmt: skip
    """Train the pair on ``frames`` (:func:`tvfdit.pretrain.frames.load_frames`); ``tokenizer``: an
    :class:`~tvfdit.encoders.tokenizer.HFTokenizer`. Returns the model in eval mode and the loss history."""
    from tqdm.auto import tqdm

    from tvfdit.encoders.preprocess import siglip_transform
    from tvfdit.pretrain.vision import adamw_warmup_cosine, augment, optimizer_step

    s = sig.image_size
    if frames["rgb"].shape[1:3] != (s, s):
        raise ConfigError(
            f"the frames are {frames['rgb'].shape[1]} px and SigLIP2 takes {s} px: render them at {s} px"
        )
    model = build_siglip_model(sig, tokenizer.tok, cfg.seed)
    transform = siglip_transform(processor_config(s), s)
    gen = torch.Generator().manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    rgb = torch.from_numpy(frames["rgb"]).permute(0, 3, 1, 2)  # (F, 3, S, S) uint8
    kinds, depth = torch.from_numpy(frames["kinds"]), torch.zeros(frames["kinds"].shape, dtype=torch.int32)
    params = list(model.parameters())
    opt, sched = adamw_warmup_cosine(params, cfg)
    model.train()
    history, start = [], time.perf_counter()
    bar = tqdm(range(cfg.steps), desc="pretrain siglip2", unit="step", disable=not progress)
    for step in bar:
        idx = torch.randint(0, len(rgb), (cfg.batch_size,), generator=gen)
        x, k, _ = augment(rgb[idx], kinds[idx], depth[idx], cfg, gen)
        loss, parts = siglip_step_loss(model, tokenizer, transform, x, k, frames["task"][idx.numpy()],
                                       task_names, cfg.regions, rng)  # fmt: skip
        optimizer_step(loss, params, opt, sched)
        if step % 50 == 0 or step == cfg.steps - 1:
            history.append({"step": step, "loss": loss.item(), **parts,
                            "seconds": round(time.perf_counter() - start, 1)})  # fmt: skip
            bar.set_postfix(loss=f"{loss.item():.3f}")
    bar.close()
    log(f"pretrain siglip2: loss {history[0]['loss']:.3f} -> {history[-1]['loss']:.3f} in {cfg.steps} steps")
    model.eval().requires_grad_(False)
    return model, history


@torch.no_grad()
def retrieval_probe(model, tokenizer, frames: dict[str, np.ndarray], task_names: tuple[str, ...],
                    batch: int = 64) -> dict:  # fmt: skip
    """On (held-out) ``frames``: for each kind a frame shows (of those with two kinds or more), does
    the kind's first phrase score its own pooled region above every other kind's region in the frame?
    And does each frame score its own task's concise prompt above the other tasks'? Returns
    ``{"objects": accuracy, "objects_chance": mean 1 / kinds shown, "per_kind": {...}, "pairs": n,
    "tasks": accuracy, "tasks_chance": 1 / tasks}``."""
    from tvfdit.encoders.preprocess import siglip_transform

    s = int(model.config.vision_config.image_size)
    transform = siglip_transform(processor_config(s), s)
    texts = [PHRASES[k][0] for k in KINDS[1:]] + [task_prompts(t)[0] for t in task_names]
    txt = F.normalize(model.text_model(input_ids=tokenizer(texts)["input_ids"]).pooler_output, dim=-1)
    kind_txt, task_txt = txt[: len(KINDS) - 1], txt[len(KINDS) - 1 :]
    hits: dict[str, list[bool]] = {}
    chance, task_hits = [], []
    for i in range(0, len(frames["rgb"]), batch):
        rgb = torch.from_numpy(frames["rgb"][i : i + batch]).permute(0, 3, 1, 2)
        kinds = torch.from_numpy(frames["kinds"][i : i + batch])
        vis = model.vision_model(pixel_values=transform(rgb))
        tokens = vis.last_hidden_state
        shares = kind_shares(kinds, s // round(math.sqrt(tokens.shape[1])))
        img = F.normalize(vis.pooler_output, dim=-1)
        task_hits += ((img @ task_txt.T).argmax(-1).numpy() == frames["task"][i : i + batch]).tolist()
        for b in range(len(rgb)):
            present = named_kinds(kinds[b].numpy())
            if len(present) < 2:
                continue
            kd = torch.tensor(present)
            region = F.normalize(pool_regions(tokens, shares, torch.full_like(kd, b), kd), dim=-1)
            scores = kind_txt[kd - 1] @ region.T  # (n, n): phrase of kind a x region of kind b
            for a, ok in zip(present, (scores.argmax(-1) == torch.arange(len(kd))).tolist(), strict=True):
                hits.setdefault(KINDS[a], []).append(ok)
            chance.append(1.0 / len(present))
    every = [h for v in hits.values() for h in v]
    return {
        "objects": round(float(np.mean(every)), 4) if every else None,
        "objects_chance": round(float(np.mean(chance)), 4) if chance else None,
        "pairs": len(every),
        "per_kind": {k: round(float(np.mean(v)), 4) for k, v in sorted(hits.items())},
        "tasks": round(float(np.mean(task_hits)), 4),
        "tasks_chance": round(1.0 / len(task_names), 4),
    }


def save_siglip(model, tokenizer, folder: Path) -> Path:
    """The pair as a transformers ``SiglipModel`` folder: ``config.json``, ``model.safetensors``, the
    tokenizer's ``tokenizer.json`` / ``tokenizer_config.json`` and ``preprocessor_config.json``."""
    from tvfdit.encoders.preprocess import write_processor_config
    from tvfdit.encoders.siglip2 import quiet_transformers
    from tvfdit.pretrain.text import save_tokenizer

    folder.mkdir(parents=True, exist_ok=True)
    with quiet_transformers():
        model.save_pretrained(str(folder), safe_serialization=True)
    save_tokenizer(tokenizer, folder)
    write_processor_config(folder, processor_config(int(model.config.vision_config.image_size)))
    return folder
