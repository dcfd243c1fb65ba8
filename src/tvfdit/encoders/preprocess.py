"""Image preprocessing in torch, as each encoder's reference does it: uint8 batches -> model inputs.

An :class:`ImageTransform` holds one encoder's reference parameters (resize filter, how a non-square
image becomes square, mean and std) and applies them to a uint8 (N, 3, H, W) batch on whatever
device it is on. Resizing follows PIL's resampling (the filter's support widened by the scale when
shrinking, weights renormalised at the borders; what ``torch.nn.functional.interpolate(...,
antialias=True)``, torchvision and PIL all compute), one separable pass per axis, each pass
rounded and clipped to 0..255 like the references' uint8 intermediate images. The parity tests in
``tests/encoders/test_preprocess_parity.py`` compare the result with timm's and transformers' own
transforms.
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
HALF_MEAN = (0.5, 0.5, 0.5)
HALF_STD = (0.5, 0.5, 0.5)

Filter = Literal["bilinear", "bicubic", "lanczos"]
Fit = Literal["squash", "center_crop", "longest_edge_then_squash"]

# Bump when a transform's behaviour changes in a way its parameters do not show (a new rounding step,
# a new filter implementation): the feature cache's fingerprint and checkpoints record it.
PREPROCESSING_VERSION = 2


def _triangle(x: torch.Tensor) -> torch.Tensor:
    return (1.0 - x.abs()).clamp_(min=0.0)


def _cubic(x: torch.Tensor, a: float = -0.5) -> torch.Tensor:  # PIL's (and torch's antialiased) a = -0.5
    x = x.abs()
    near = ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0
    far = (((x - 5.0) * x + 8.0) * x - 4.0) * a
    return torch.where(x < 1.0, near, torch.where(x < 2.0, far, torch.zeros_like(x)))


def _lanczos3(x: torch.Tensor) -> torch.Tensor:
    return torch.where(x.abs() < 3.0, torch.sinc(x) * torch.sinc(x / 3.0), torch.zeros_like(x))


_FILTERS = {"bilinear": (_triangle, 1.0), "bicubic": (_cubic, 2.0), "lanczos": (_lanczos3, 3.0)}


@functools.lru_cache(maxsize=64)
def resample_matrix(n_in: int, n_out: int, filter: Filter) -> torch.Tensor:
    """(n_out, n_in) float64 weights of PIL's 1-D resampling from ``n_in`` to ``n_out`` samples."""
    fn, support = _FILTERS[filter]
    scale = n_in / n_out
    fscale = max(scale, 1.0)  # shrinking: the filter widens to cover every input sample (antialias)
    support = support * fscale
    center = (torch.arange(n_out, dtype=torch.float64) + 0.5) * scale  # (n_out,)
    lo = (center - support + 0.5).floor().clamp(min=0)
    hi = (center + support + 0.5).floor().clamp(max=n_in)
    i = torch.arange(n_in, dtype=torch.float64)
    w = fn((i[None, :] - center[:, None] + 0.5) / fscale)  # (n_out, n_in)
    w = w * ((i[None, :] >= lo[:, None]) & (i[None, :] < hi[:, None]))
    return w / w.sum(dim=1, keepdim=True)


def resize_uint8_grid(x: torch.Tensor, size: tuple[int, int], filter: Filter) -> torch.Tensor:
    """float (N, 3, H, W) holding 0..255 -> (N, 3, h, w) on the uint8 grid: a horizontal then a vertical
    pass (PIL's order), each rounded and clipped to 0..255 as PIL and torchvision's uint8 kernels do."""
    h, w = size
    if x.shape[-1] != w:
        mw = resample_matrix(x.shape[-1], w, filter).to(x.device, x.dtype)
        x = (x @ mw.T).round_().clamp_(0.0, 255.0)
    if x.shape[-2] != h:
        mh = resample_matrix(x.shape[-2], h, filter).to(x.device, x.dtype)
        x = (mh @ x).round_().clamp_(0.0, 255.0)
    return x


def _shortest_edge_size(h: int, w: int, short: int) -> tuple[int, int]:
    """torchvision ``Resize(int)``: the shorter edge to ``short``, the longer in proportion (truncated)."""
    if h <= w:
        return short, int(short * w / h)
    return int(short * h / w), short


def _longest_edge_size(h: int, w: int, longest: int) -> tuple[int, int]:
    """SmolVLM's / Idefics3's ``resize``: the longer edge to ``longest``, the shorter in proportion,
    truncated and rounded up to an even number (transformers ``_resize_output_size_rescale_to_max_len``)."""
    if w >= h:
        hh = int(longest / (w / h))
        return hh + hh % 2, longest
    ww = int(longest * (w / h))
    return longest, ww + ww % 2


def _center_crop(x: torch.Tensor, size: int) -> torch.Tensor:
    """torchvision ``CenterCrop``: offsets ``int(round((H - S) / 2))``."""
    h, w = x.shape[-2:]
    top, left = round((h - size) / 2.0), round((w - size) / 2.0)
    return x[..., top : top + size, left : left + size]


@dataclass(frozen=True)
class ImageTransform:
    """One encoder's input transform: uint8 (N, 3, H, W) -> float32 (N, 3, S, S), normalised.

    ``fit`` is how an image of any shape becomes S x S, as the encoder's reference does it:
    ``squash`` resizes to S x S (aspect ratio not kept: transformers' SigLIP); ``center_crop`` resizes
    the shorter edge to ``floor(S / crop_pct)`` and cuts the centre (timm's eval transform);
    ``longest_edge_then_squash`` first resizes the longer edge to ``longest_edge`` (aspect kept), then
    squashes to S x S (the SmolVLM processor's global image). ``source`` says where the values came from.
    """

    size: int
    filter: Filter
    fit: Fit
    mean: tuple[float, float, float]
    std: tuple[float, float, float]
    crop_pct: float = 1.0
    longest_edge: int = 0
    source: str = ""

    def __call__(self, images: torch.Tensor) -> torch.Tensor:
        if images.dtype != torch.uint8:
            raise TypeError(f"images must be uint8 (0..255), got {images.dtype}")
        x = images.float()
        h, w = x.shape[-2:]
        s = self.size
        if self.fit == "squash":
            x = resize_uint8_grid(x, (s, s), self.filter)
        elif self.fit == "center_crop":
            short = math.floor(s / self.crop_pct)
            x = _center_crop(resize_uint8_grid(x, _shortest_edge_size(h, w, short), self.filter), s)
        else:  # the intermediate image is large (2048 px for SmolVLM2): a few images at a time
            big = _longest_edge_size(h, w, self.longest_edge)
            x = torch.cat(
                [
                    resize_uint8_grid(resize_uint8_grid(part, big, self.filter), (s, s), self.filter)
                    for part in x.split(4)
                ]
            )
        return normalize_image(x.div_(255.0), self.mean, self.std)

    def signature(self) -> dict[str, object]:
        """The parameters, for fingerprints and checkpoints (``source`` left out: it is a comment)."""
        return {
            "size": self.size,
            "filter": self.filter,
            "fit": self.fit,
            "mean": list(self.mean),
            "std": list(self.std),
            "crop_pct": self.crop_pct,
            "longest_edge": self.longest_edge,
        }


def normalize_image(x: torch.Tensor, mean: tuple[float, ...], std: tuple[float, ...]) -> torch.Tensor:
    """(N, 3, S, S) in [0, 1] -> (x - mean) / std per channel."""
    m = torch.tensor(mean, device=x.device, dtype=x.dtype)[None, :, None, None]
    s = torch.tensor(std, device=x.device, dtype=x.dtype)[None, :, None, None]
    return (x - m) / s


# ------------------------------------------------------------------------- the references' parameters
_TIMM_FILTERS = {"bilinear": "bilinear", "bicubic": "bicubic", "lanczos": "lanczos"}
_PIL_RESAMPLE = {1: "lanczos", 2: "bilinear", 3: "bicubic"}  # PIL.Image.Resampling codes

# google/siglip2-base-patch16-224, preprocessor_config.json: SiglipImageProcessor, "resample": 2
# (bilinear), "size": {"height": 224, "width": 224}, "rescale_factor": 1/255, "image_mean" = "image_std"
# = [0.5, 0.5, 0.5]. Used where a checkpoint brings no preprocessor_config.json (random weights).
SIGLIP2_PROCESSOR = {
    "image_processor_type": "SiglipImageProcessor",
    "do_resize": True,
    "resample": 2,
    "do_rescale": True,
    "rescale_factor": 1 / 255,
    "do_normalize": True,
    "image_mean": list(HALF_MEAN),
    "image_std": list(HALF_STD),
}
# HuggingFaceTB/SmolVLM2-256M-Video-Instruct, preprocessor_config.json: SmolVLMImageProcessor,
# "resample": 1 (lanczos), "size": {"longest_edge": 2048}, "max_image_size": {"longest_edge": 512},
# "rescale_factor": 1/255, mean = std = 0.5. 2048 = 4 x 512; a smaller (random) tower keeps the ratio.
SMOLVLM2_PROCESSOR = {
    "image_processor_type": "SmolVLMImageProcessor",
    "do_resize": True,
    "resample": 1,
    "do_rescale": True,
    "rescale_factor": 1 / 255,
    "do_normalize": True,
    "image_mean": list(HALF_MEAN),
    "image_std": list(HALF_STD),
    "size_ratio": 4,
}


class PreprocessingError(ValueError):
    """An encoder's reference preprocessing asks for something this package does not reproduce."""


def timm_transform(model: Any, size: int) -> ImageTransform:
    """DINOv3's eval transform from timm's ``pretrained_cfg`` of ``model`` (it ships inside timm, so
    this works offline), at our resolution ``size``: the model's 256 px default is replaced, since
    the paper feeds 224 px images for a 14 x 14 patch grid shared with SigLIP2."""
    from timm.data import resolve_model_data_config

    cfg = resolve_model_data_config(model)
    name = getattr(model, "pretrained_cfg", {}).get("hf_hub_id") or type(model).__name__
    interp, mode = cfg["interpolation"], cfg.get("crop_mode") or "center"
    if interp not in _TIMM_FILTERS or mode not in ("center", "squash"):
        raise PreprocessingError(
            f"timm's pretrained_cfg of {name} asks for interpolation={interp!r}, crop_mode={mode!r}; "
            "tvfdit reproduces bilinear/bicubic/lanczos with crop_mode center or squash"
        )
    crop_pct = float(cfg.get("crop_pct") or 0.875)
    if mode == "squash" and crop_pct != 1.0:
        raise PreprocessingError(f"timm's pretrained_cfg of {name}: squash with crop_pct={crop_pct} != 1")
    return ImageTransform(
        size=size,
        filter=_TIMM_FILTERS[interp],
        fit="center_crop" if mode == "center" else "squash",
        mean=tuple(cfg["mean"]),
        std=tuple(cfg["std"]),
        crop_pct=crop_pct,
        source=f"timm pretrained_cfg of {name}",
    )


def read_processor_config(folder: Path | None, default: dict[str, Any]) -> tuple[dict[str, Any], str]:
    """``(preprocessor_config.json of folder, where from)``, or ``default`` when the folder has none."""
    file = folder / "preprocessor_config.json" if folder is not None else None
    if file is not None and file.is_file():
        return json.loads(file.read_text()), str(file.name)
    return dict(default), "the checkpoint's documented preprocessor_config.json (tvfdit defaults)"


def write_processor_config(folder: Path, proc: dict[str, Any]) -> None:
    """Save the image processor's parameters beside a checkpoint's encoder files."""
    (folder / "preprocessor_config.json").write_text(json.dumps(proc, indent=2))


def _filter_of(proc: dict[str, Any], who: str) -> Filter:
    code = int(proc.get("resample", 2))
    if code not in _PIL_RESAMPLE:
        raise PreprocessingError(
            f"{who}: resample={code} is not reproduced (1 lanczos, 2 bilinear, 3 bicubic)"
        )
    return _PIL_RESAMPLE[code]  # type: ignore[return-value]


def _check_unit_rescale(proc: dict[str, Any], who: str) -> None:
    ok = proc.get("do_rescale", True) and abs(float(proc.get("rescale_factor", 1 / 255)) - 1 / 255) < 1e-9
    if not ok or not proc.get("do_normalize", True) or not proc.get("do_resize", True):
        raise PreprocessingError(
            f"{who}: only do_resize, do_rescale (1/255) and do_normalize all on are reproduced, got {proc}"
        )


def siglip_transform(proc: dict[str, Any], size: int, source: str = "") -> ImageTransform:
    """transformers' ``SiglipImageProcessor``: squash to size x size, rescale, normalise."""
    who = f"SigLIP2 {source}"
    _check_unit_rescale(proc, who)
    want = proc.get("size") or {"height": size, "width": size}
    if (want.get("height"), want.get("width")) != (size, size):
        raise PreprocessingError(f"{who}: size {want} does not match the vision tower's {size} x {size}")
    return ImageTransform(
        size=size,
        filter=_filter_of(proc, who),
        fit="squash",
        mean=tuple(proc["image_mean"]),
        std=tuple(proc["image_std"]),
        source=source,
    )


def smolvlm_transform(proc: dict[str, Any], size: int, source: str = "") -> ImageTransform:
    """transformers' ``SmolVLMImageProcessor`` with ``do_image_splitting=False`` (one global tile): the
    longer edge to ``size["longest_edge"]``, then squashed to ``max_image_size`` x ``max_image_size``."""
    who = f"SmolVLM2 {source}"
    _check_unit_rescale(proc, who)
    tile = (proc.get("max_image_size") or {}).get("longest_edge", size)
    if tile != size:
        raise PreprocessingError(f"{who}: max_image_size {tile} does not match the vision tower's {size}")
    longest = (proc.get("size") or {}).get("longest_edge") or proc.get("size_ratio", 4) * size
    return ImageTransform(
        size=size,
        filter=_filter_of(proc, who),
        fit="longest_edge_then_squash",
        mean=tuple(proc["image_mean"]),
        std=tuple(proc["image_std"]),
        longest_edge=int(longest),
        source=source,
    )
