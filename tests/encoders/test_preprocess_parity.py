"""Our image inputs equal the references' own transforms (timm's eval transform, transformers' image
processors) on random uint8 images of several shapes, offline.

Tolerance: two uint8 steps after normalisation (2/255/std), a mean under 2e-3. The references resize
in uint8 (PIL, or torchvision's uint8 kernels) with fixed-point weights; we resize in float with the
same weights and round each pass to the uint8 grid, so a value within float error of a .5 boundary can
round the other way (one step), and a horizontal pass's step can carry into the vertical pass (two).
The mean shows how rare that is: a different filter, crop or normalisation is off by 0.1 to 1.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from tvfdit.config import get_preset
from tvfdit.encoders import DinoV3Encoder, VisionLanguageEncoders
from tvfdit.encoders.preprocess import (
    SIGLIP2_PROCESSOR,
    SMOLVLM2_PROCESSOR,
    PreprocessingError,
    read_processor_config,
    resample_matrix,
    siglip_transform,
    smolvlm_transform,
)

SHAPES = [(224, 224), (240, 320), (300, 200), (100, 100)]


def _image(shape: tuple[int, int], seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (*shape, 3), dtype=np.uint8)


def _batch(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(a).permute(2, 0, 1)[None]  # (1, 3, H, W) uint8


def _assert_close(ours: torch.Tensor, ref: torch.Tensor, std: float) -> None:
    assert ours.shape == ref.shape
    diff = (ours - ref).abs()
    assert diff.max() <= 2 / 255 / std + 1e-5  # two uint8 steps at most
    assert diff.mean() <= 2e-3  # and rarely: a rounding tie, not a different filter or crop


@pytest.fixture(scope="module")
def dinov3():
    cfg = get_preset("paper").encoder.dinov3
    with torch.device("meta"):  # the transform needs the model's pretrained_cfg, not its weights
        return DinoV3Encoder(cfg)


@pytest.mark.parametrize("shape", SHAPES)
def test_dinov3_input_equals_timm_eval_transform(dinov3, shape):
    import timm.data

    # timm's own pretrained_cfg of vit_small_patch16_dinov3.lvd1689m (ships inside timm), at the
    # paper's 224 px in place of the model's 256 px default
    cfg = timm.data.resolve_model_data_config(dinov3.model)
    assert (cfg["interpolation"], cfg["crop_pct"], cfg["crop_mode"]) == ("bicubic", 1.0, "center")
    reference = timm.data.create_transform(**{**cfg, "input_size": (3, 224, 224)})
    a = _image(shape, seed=sum(shape))
    ref = reference(Image.fromarray(a))[None]
    _assert_close(dinov3.transform(_batch(a)), ref, std=min(cfg["std"]))


def _siglip_processor():
    from transformers import SiglipImageProcessor

    # google/siglip2-base-patch16-224, preprocessor_config.json (as mirrored on the Hugging Face hub
    # with the checkpoint, e.g. AXERA-TECH/siglip2-base-patch16-224 tokenizer/preprocessor_config.json):
    # SiglipImageProcessor, do_resize, resample 2 (bilinear), size 224 x 224, do_rescale with
    # rescale_factor 1/255, do_normalize with image_mean = image_std = [0.5, 0.5, 0.5].
    return SiglipImageProcessor(
        do_resize=True,
        size={"height": 224, "width": 224},
        resample=2,
        do_rescale=True,
        rescale_factor=0.00392156862745098,
        do_normalize=True,
        image_mean=[0.5, 0.5, 0.5],
        image_std=[0.5, 0.5, 0.5],
    )


@pytest.mark.parametrize("shape", SHAPES)
def test_siglip2_input_equals_siglip_image_processor(shape):
    transform = siglip_transform(SIGLIP2_PROCESSOR, 224)
    a = _image(shape, seed=1 + sum(shape))
    ref = _siglip_processor()(images=_batch(a)[0], return_tensors="pt")["pixel_values"]
    _assert_close(transform(_batch(a)), ref, std=0.5)


@pytest.mark.parametrize("shape", [(224, 224), (240, 320)])
def test_smolvlm2_input_equals_smolvlm_image_processor(shape):
    from transformers import SmolVLMImageProcessorPil

    # HuggingFaceTB/SmolVLM2-256M-Video-Instruct, preprocessor_config.json: SmolVLMImageProcessor,
    # resample 1 (lanczos), size {"longest_edge": 2048}, max_image_size {"longest_edge": 512},
    # rescale_factor 1/255, image_mean = image_std = [0.5, 0.5, 0.5]. do_image_splitting=False: our
    # encoder feeds the one global 512 px tile. The PIL backend: torchvision's lanczos falls back to
    # bicubic off the CPU, and on the CPU differs from PIL's by ~2e-4 on average.
    reference = SmolVLMImageProcessorPil(
        do_convert_rgb=True,
        do_image_splitting=False,
        do_resize=True,
        size={"longest_edge": 2048},
        max_image_size={"longest_edge": 512},
        resample=1,
        do_rescale=True,
        rescale_factor=0.00392156862745098,
        do_normalize=True,
        image_mean=[0.5, 0.5, 0.5],
        image_std=[0.5, 0.5, 0.5],
        do_pad=True,
    )
    a = _image(shape, seed=2 + sum(shape))
    ref = reference(images=[[Image.fromarray(a)]], return_tensors="pt")["pixel_values"][0]
    _assert_close(smolvlm_transform(SMOLVLM2_PROCESSOR, 512)(_batch(a)), ref, std=0.5)


@pytest.mark.parametrize("n_in,n_out", [(10, 4), (7, 19)])
@pytest.mark.parametrize("mode", ["bilinear", "bicubic"])
def test_resample_weights_equal_torch_antialiased_interpolate(n_in, n_out, mode):
    basis = torch.eye(n_in, dtype=torch.float64)[None, None]  # row i: the impulse at input i
    torch_w = torch.nn.functional.interpolate(basis, size=(n_in, n_out), mode=mode, antialias=True)
    w = resample_matrix(n_in, n_out, mode)
    assert torch.allclose(w, torch_w[0, 0].T, atol=1e-6)  # widened support, renormalised at borders


def test_processor_config_is_read_from_the_checkpoint_files(tmp_path):
    (tmp_path / "preprocessor_config.json").write_text(
        '{"resample": 3, "size": {"height": 224, "width": 224}, "rescale_factor": 0.00392156862745098,'
        ' "image_mean": [0.1, 0.2, 0.3], "image_std": [0.4, 0.5, 0.6]}'
    )
    proc, source = read_processor_config(tmp_path, SIGLIP2_PROCESSOR)
    t = siglip_transform(proc, 224, source)
    assert (t.filter, t.mean, t.std) == ("bicubic", (0.1, 0.2, 0.3), (0.4, 0.5, 0.6))
    with pytest.raises(PreprocessingError, match="does not match the vision tower"):
        siglip_transform(proc, 112)


def test_each_tower_gets_its_own_transform_on_non_square_images():
    enc = VisionLanguageEncoders(get_preset("tiny").encoder)
    assert enc.dinov3.transform.fit == "center_crop" and enc.siglip2_vision.transform.fit == "squash"
    images = torch.randint(0, 256, (2, 3, 96, 160), dtype=torch.uint8)
    assert enc.encode_images(images).shape == (2, 49, 192 + 128)
