import pytest
import torch

from tvfdit.config import get_preset
from tvfdit.encoders import ByteTokenizer, VisionLanguageEncoders
from tvfdit.encoders.preprocess import IMAGENET_MEAN, IMAGENET_STD, ImageTransform


def test_preprocess_resize_and_normalise():
    img = torch.full((1, 3, 64, 64), 255, dtype=torch.uint8)
    t = ImageTransform(32, "bicubic", "center_crop", IMAGENET_MEAN, IMAGENET_STD)
    y = t(img)
    assert y.shape == (1, 3, 32, 32)
    want = torch.tensor([(1 - m) / s for m, s in zip(IMAGENET_MEAN, IMAGENET_STD)])
    assert torch.allclose(y, want[None, :, None, None].expand_as(y))  # white stays white, normalised
    with pytest.raises(TypeError, match="uint8"):
        t(img.float())


def test_byte_tokenizer_pads_and_truncates():
    tok = ByteTokenizer(max_length=6)
    out = tok(["ab", "abcdefgh"])
    assert out["input_ids"].tolist() == [[97 + 3, 98 + 3, 1, 0, 0, 0], [100, 101, 102, 103, 104, 1]]
    assert out["attention_mask"].tolist() == [[1, 1, 1, 0, 0, 0], [1] * 6]


def test_tiny_encoders_are_frozen_and_shaped():
    enc = VisionLanguageEncoders(get_preset("tiny").encoder)
    assert all(not p.requires_grad for p in enc.parameters())
    enc.train()
    assert not any(m.training for m in enc.modules())  # frozen encoders stay in eval mode
    feats = enc.encode_images(torch.randint(0, 256, (4, 3, 112, 112), dtype=torch.uint8))
    assert feats.shape == (4, 49, 192 + 128)  # DINOv3 prefix tokens dropped, SigLIP2 concatenated per patch
    assert not feats.requires_grad
    text = enc.encode_text(["pick up the cube", "insert the peg"])
    assert text.shape == (2, 16, 128)
    assert not torch.allclose(text[0], text[1])
