"""The DINOv3-shaped ViT's dense objective: each patch token predicts what lies where inside its patch.

For each patch of 16 x 16 px a linear head predicts, for each of its ``grid x grid`` sub-cells, the
share of each kind (:data:`~tvfdit.pretrain.kinds.KINDS`) among the cell's pixels (soft cross-entropy,
kinds weighted by the inverse square root of their frequency, so that a 4-pixel tube counts) and the
cell's mean log depth. The head is linear so the tokens must carry this linearly: what the adapter's
cross-attention and linear projections can read. The ViT is the exact timm model the preset builds
(:func:`tvfdit.encoders.dinov3.timm_kwargs`) and sees its pixels through the encoder's own transform.
Augmentation: colour jitter and small crops (image and labels cropped alike).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from tvfdit.config import ConfigError, DinoV3Config
from tvfdit.pretrain.kinds import KINDS

PATCH = 16
MAX_DEPTH_M = 3.0  # depth beyond (the background's far plane included) counts as this far


@dataclass(frozen=True)
class VisionPretrainConfig:
    """The dense objective's training: ``steps`` AdamW steps of ``batch_size`` frames."""

    steps: int = 600
    batch_size: int = 32
    lr: float = 1e-3
    weight_decay: float = 0.05
    warmup: int = 50
    grid: int = 4  # sub-cells per patch side (4: 4 x 4 px cells at 16 px patches)
    depth_weight: float = 1.0
    crop: float = 0.85  # crops keep at least this fraction of the image side
    jitter: float = 0.2  # brightness / contrast / saturation jitter amplitude
    seed: int = 0

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch_size < 1:
            raise ConfigError(
                f"VisionPretrainConfig: steps={self.steps} and batch_size={self.batch_size} must be >= 1"
            )
        if PATCH % self.grid:
            raise ConfigError(f"VisionPretrainConfig.grid={self.grid} must divide the patch size {PATCH}")
        if not 0.5 <= self.crop <= 1.0:
            raise ConfigError(f"VisionPretrainConfig.crop={self.crop} must be in [0.5, 1]")
        if not 0.0 <= self.jitter < 1.0:
            raise ConfigError(f"VisionPretrainConfig.jitter={self.jitter} must be in [0, 1)")

    def to_dict(self) -> dict:
        return asdict(self)


class DenseHead(nn.Module):
    """(B, P, D) patch tokens -> kind logits (B, P, G*G, K) and log depth (B, P, G*G)."""

    def __init__(self, dim: int, grid: int, kinds: int = len(KINDS)) -> None:
        super().__init__()
        self.grid, self.kinds = grid, kinds
        self.proj = nn.Linear(dim, grid * grid * (kinds + 1))

    def forward(self, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b, p, _ = tokens.shape
        out = self.proj(tokens).view(b, p, self.grid * self.grid, self.kinds + 1)  # (B, P, G*G, K+1)
        return out[..., :-1], out[..., -1]


def dense_targets(
    kinds: torch.Tensor, depth_mm: torch.Tensor, grid: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """uint8 kinds (B, S, S) and uint16-valued depth (B, S, S) -> per patch and sub-cell: kind shares
    (B, P, G*G, K), mean log depth (B, P, G*G) and the share of the cell that is not background
    (B, P, G*G), P = (S / 16)^2 in row-major patch order (the ViT's)."""
    b, s, _ = kinds.shape
    cell, n = PATCH // grid, s // PATCH
    onehot = F.one_hot(kinds.long(), len(KINDS)).permute(0, 3, 1, 2).float()  # (B, K, S, S)
    shares = F.avg_pool2d(onehot, cell)  # (B, K, n*G, n*G)
    d = (depth_mm.float() / 1000.0).clamp(0.05, MAX_DEPTH_M).log()
    fg = (kinds > 0).float()
    fg_share = F.avg_pool2d(fg[:, None], cell)[:, 0]  # (B, n*G, n*G)
    d_mean = F.avg_pool2d((d * fg)[:, None], cell)[:, 0] / fg_share.clamp_min(1e-6)

    def per_patch(x: torch.Tensor) -> torch.Tensor:  # (B, ..., n*G, n*G) -> (B, P, G*G, ...)
        lead = x.shape[1:-2]
        x = x.reshape(b, *lead, n, grid, n, grid)
        dims = len(lead)
        order = (0, dims + 1, dims + 3, dims + 2, dims + 4, *range(1, dims + 1))
        return x.permute(order).reshape(b, n * n, grid * grid, *lead)

    return per_patch(shares), per_patch(d_mean), per_patch(fg_share)


def kind_weights(kinds: np.ndarray) -> torch.Tensor:
    """(K,) loss weight of each kind: 1 / sqrt(its pixel frequency), mean 1 over the kinds present."""
    counts = np.bincount(kinds.reshape(-1), minlength=len(KINDS)).astype(np.float64)
    freq = counts / counts.sum()
    w = np.where(counts > 0, 1.0 / np.sqrt(np.maximum(freq, 1e-12)), 0.0)
    return torch.tensor(w / w[counts > 0].mean(), dtype=torch.float32)


def dense_loss(head: DenseHead, tokens: torch.Tensor, targets, weights: torch.Tensor, depth_weight: float):
    """The objective (fp32): weighted soft cross-entropy of the kinds + L1 of the log depth."""
    shares, depth, fg = targets
    logits, pred_depth = head(tokens.float())
    logp = logits.log_softmax(-1)
    ce = -(shares * weights * logp).sum(-1) / (shares * weights).sum(-1).clamp_min(1e-6)  # (B, P, G*G)
    depth_l1 = ((pred_depth - depth).abs() * fg).sum() / fg.sum().clamp_min(1.0)
    return ce.mean() + depth_weight * depth_l1, {
        "kinds": float(ce.mean().detach()),
        "depth": float(depth_l1.detach()),
    }


def augment(rgb: torch.Tensor, kinds: torch.Tensor, depth: torch.Tensor, cfg: VisionPretrainConfig,
            gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:  # fmt: skip
    """uint8 (B, 3, S, S), kinds (B, S, S), depth (B, S, S): one random crop per frame (side in
    [crop, 1] x S, resized back to S; labels by nearest neighbour) and colour jitter."""
    b, _, s, _ = rgb.shape
    out_rgb, out_k, out_d = torch.empty_like(rgb), torch.empty_like(kinds), torch.empty_like(depth)
    for i in range(b):
        side = round(s * (cfg.crop + (1 - cfg.crop) * float(torch.rand((), generator=gen))))
        y, x = (int(torch.randint(0, s - side + 1, (), generator=gen)) for _ in range(2))
        crop = rgb[i : i + 1, :, y : y + side, x : x + side].float()
        out_rgb[i] = (
            F.interpolate(crop, size=(s, s), mode="bilinear", align_corners=False)[0]
            .round()
            .clamp(0, 255)
            .to(rgb.dtype)
        )
        lab = torch.stack(
            [kinds[i, y : y + side, x : x + side].float(), depth[i, y : y + side, x : x + side].float()]
        )
        lab = F.interpolate(lab[None], size=(s, s), mode="nearest")[0]
        out_k[i], out_d[i] = lab[0].to(kinds.dtype), lab[1].to(depth.dtype)
    if cfg.jitter > 0:
        j = lambda: 1.0 + cfg.jitter * (2 * torch.rand(b, 1, 1, 1, generator=gen) - 1)  # noqa: E731
        x = out_rgb.float() / 255.0
        x = x * j()  # brightness
        mean = x.mean(dim=(1, 2, 3), keepdim=True)
        x = (x - mean) * j() + mean  # contrast
        grey = x.mean(dim=1, keepdim=True)
        x = (x - grey) * j() + grey  # saturation
        out_rgb = (x.clamp(0, 1) * 255).round().to(torch.uint8)
    return out_rgb, out_k, out_d


def build_trainable_vit(cfg: DinoV3Config, seed: int):
    """``(timm ViT, transform)``: the preset's DINOv3 architecture at random weights drawn from ``seed``,
    trainable, and the encoder's own pixel transform."""
    from tvfdit.encoders.dinov3 import DinoV3Encoder

    torch.manual_seed(seed)
    encoder = DinoV3Encoder(cfg, "random")
    model = encoder.model
    model.requires_grad_(True)
    return model, encoder.transform


def pretrain_vision(dino: DinoV3Config, cfg: VisionPretrainConfig, frames: dict[str, np.ndarray],
                    progress: bool = True, log=print) -> tuple[nn.Module, list[dict]]:  # fmt: skip
    """Train the ViT of ``dino`` on ``frames`` (:func:`tvfdit.pretrain.frames.load_frames`); returns
    it in eval mode and the loss history (one record per 50 steps)."""
    s = dino.image_size
    if frames["rgb"].shape[1:3] != (s, s):
        raise ConfigError(
            f"the frames are {frames['rgb'].shape[1]} px and the ViT takes {s} px: render the frame set at "
            f"--image-size {s}"
        )
    model, transform = build_trainable_vit(dino, cfg.seed)
    prefix = int(model.num_prefix_tokens)

    def tokens_of(x: torch.Tensor) -> torch.Tensor:  # uint8 (B, 3, S, S) -> (B, P, D)
        return model.forward_features(transform(x))[:, prefix:]

    history = train_dense(model, tokens_of, int(model.embed_dim), s, cfg, frames, "vision", progress, log)
    return model, history


def train_dense(model: nn.Module, tokens_of, dim: int, label_size: int, cfg: VisionPretrainConfig,
                frames: dict[str, np.ndarray], name: str, progress: bool = True, log=print) -> list[dict]:  # fmt: skip
    """The dense objective's loop for any ViT: ``tokens_of(uint8 (B, 3, S, S)) -> (B, P, D)`` patch
    tokens of 16 px patches of a ``label_size`` px input (the frames' labels are resized to it by
    nearest neighbour). Trains ``model`` (and a fresh :class:`DenseHead`) in place, leaves it in eval
    mode and frozen; returns the loss history (one record per 50 steps)."""
    from tqdm.auto import tqdm

    gen = torch.Generator().manual_seed(cfg.seed)
    head = DenseHead(dim, cfg.grid)
    weights = kind_weights(frames["kinds"])
    rgb = torch.from_numpy(frames["rgb"]).permute(0, 3, 1, 2)  # (F, 3, S, S) uint8
    kinds, depth = torch.from_numpy(frames["kinds"]), torch.from_numpy(frames["depth"].astype(np.int32))
    params = [*model.parameters(), *head.parameters()]
    opt, sched = adamw_warmup_cosine(params, cfg)
    model.train()
    history, start = [], time.perf_counter()
    bar = tqdm(range(cfg.steps), desc=f"pretrain {name}", unit="step", disable=not progress)
    for step in bar:
        idx = torch.randint(0, len(rgb), (cfg.batch_size,), generator=gen)
        x, k, d = augment(rgb[idx], kinds[idx], depth[idx], cfg, gen)
        if k.shape[-1] != label_size:  # labels at the tower's input size (SmolVLM2 upsamples frames)
            k, d = resize_labels(k, label_size), resize_labels(d, label_size)
        loss, parts = dense_loss(head, tokens_of(x), dense_targets(k, d, cfg.grid), weights, cfg.depth_weight)
        optimizer_step(loss, params, opt, sched)
        if step % 50 == 0 or step == cfg.steps - 1:
            rec = {
                "step": step,
                "loss": loss.item(),
                **parts,
                "seconds": round(time.perf_counter() - start, 1),
            }
            history.append(rec)
            bar.set_postfix(loss=f"{loss.item():.3f}")
    bar.close()
    log(f"pretrain {name}: loss {history[0]['loss']:.3f} -> {history[-1]['loss']:.3f} in {cfg.steps} steps")
    model.eval().requires_grad_(False)
    return history


def resize_labels(labels: torch.Tensor, size: int) -> torch.Tensor:
    """(B, S, S) integer labels (kinds, depth) -> (B, size, size) by nearest neighbour."""
    out = F.interpolate(labels[:, None].float(), size=(size, size), mode="nearest")[:, 0]
    return out.round().to(labels.dtype)


def adamw_warmup_cosine(params: list[torch.Tensor], cfg: Any) -> tuple[torch.optim.Optimizer, Any]:
    """The pretraining stages' optimiser: AdamW at ``cfg.lr`` with ``cfg.weight_decay`` on matrices
    only, and a schedule of ``cfg.warmup`` linear steps then a cosine to 0 at ``cfg.steps``."""
    opt = torch.optim.AdamW(
        [{"params": [p for p in params if p.ndim >= 2], "weight_decay": cfg.weight_decay},
         {"params": [p for p in params if p.ndim < 2], "weight_decay": 0.0}], lr=cfg.lr,
    )  # fmt: skip
    return opt, torch.optim.lr_scheduler.LambdaLR(opt, lambda k: _lr_factor(k, cfg))


def optimizer_step(loss: torch.Tensor, params: list[torch.Tensor], opt: torch.optim.Optimizer, sched: Any) -> None:
    """Backward, clip the gradient norm to 1, step the optimiser and the schedule."""
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(params, 1.0)
    opt.step()
    sched.step()


def _lr_factor(step: int, cfg: Any) -> float:
    if step < cfg.warmup:
        return (step + 1) / cfg.warmup
    t = (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup)
    return 0.5 * (1 + math.cos(math.pi * min(1.0, t)))
