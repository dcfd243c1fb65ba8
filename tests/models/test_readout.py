import pytest
import torch

from tvfdit.config import (
    ActionExpertConfig,
    AdapterConfig,
    ConfigError,
    PolicyConfig,
    ReadoutConfig,
    get_preset,
)
from tvfdit.models.conditioning import AdapterConditioner, Encoded, FrameHistory
from tvfdit.models.readout import Readout


class _Encoders:  # what a conditioner reads of the frozen encoders
    vision_dim, text_dim, num_patches = 8, 6, 4


def _conditioner(patch_position=False):
    torch.manual_seed(0)
    cfg = get_preset("tiny").replace(
        adapter=AdapterConfig(width=16, heads=2, ffn=32, layers=2, patch_position=patch_position),
        expert=ActionExpertConfig(width=16, heads=2, ffn=32, layers=2, time_embed_dim=8),
        readout=ReadoutConfig(tokens=2, rank=3),
    )
    c = AdapterConditioner(cfg, _Encoders())
    with torch.no_grad():
        for p in c.readout.parameters():
            p.normal_()
    return c


def _plain(c, vision, text):
    return c(Encoded(text, vision=vision))


def test_readout_tokens_are_a_position_specific_linear_map_of_the_current_frame():
    c = _conditioner()
    a, r = c.adapter, c.readout
    vision = torch.randn(2, 3, 3, 4, 8)  # (B, T, C, P, Dv)
    text = torch.randn(2, 5, 6)
    out = _plain(c, vision, text)
    assert out.shape == (2, 5 + 3 * 2, 16)  # text tokens, then K=2 read-out tokens per camera
    proj = a.img_norm(a.img_proj(vision[:, -1]))  # (B, C, P, D) the current frames
    red = torch.einsum("bcpd,rd->bcpr", proj, r.reduce.weight) + r.reduce.bias
    for cam in range(3):
        w = r.per_camera[cam].weight.view(2, 16, 4, 3)  # (K, D, P, rank): one weight per patch position
        want = torch.einsum("bpr,kdpr->bkd", red[:, cam], w) + r.per_camera[cam].bias.view(2, 16)
        torch.testing.assert_close(out[:, 5 + 2 * cam : 7 + 2 * cam], want, atol=1e-5, rtol=1e-5)
    # older frames reach only the text tokens; moving the patches of a current frame moves its tokens
    older = vision.clone()
    older[:, :2] = torch.randn_like(older[:, :2])
    torch.testing.assert_close(_plain(c, older, text)[:, 5:], out[:, 5:])
    moved = vision.clone()
    moved[:, -1, 1] = vision[:, -1, 1].flip(1)
    got = _plain(c, moved, text)
    torch.testing.assert_close(got[:, 5:7], out[:, 5:7])  # camera 0's tokens are camera 0's
    assert not torch.allclose(got[:, 7:9], out[:, 7:9])


def test_readout_tokens_from_the_frame_history_equal_the_plain_path():
    c = _conditioner(patch_position=True)
    vision = torch.randn(1, 3, 3, 4, 8)
    text = torch.randn(1, 5, 6)
    frames = vision[0].reshape(9, 4, 8)  # frame-major: slot, then camera
    keys = [(cam, t) for t in range(3) for cam in c.config.cameras]
    history = FrameHistory()
    enc = Encoded(text, new_vision=frames, new_keys=keys, keys=keys, history=history)
    torch.testing.assert_close(c(enc), _plain(c, vision, text), atol=1e-5, rtol=1e-5)
    assert history.frames[keys[-1]][1].shape == (2, 16)  # a frame's read-out tokens are kept with it
    with pytest.raises(ValueError, match="read-out is for 4 patches per frame, got 9"):
        c.readout(torch.randn(1, 9, 16), [0])


def test_readout_config_is_checked():
    with pytest.raises(
        ConfigError, match=r"ReadoutConfig.tokens=0 must be >= 1 \(no read-out: readout=None\)"
    ):
        ReadoutConfig(tokens=0)
    with pytest.raises(ConfigError, match=r"ReadoutConfig\.rank=0 must be >= 1"):
        ReadoutConfig(tokens=2, rank=0)
    with pytest.raises(ValueError, match="need the encoder's patch count"):
        Readout(ReadoutConfig(tokens=1), 16, 3, 0)
    with pytest.raises(ConfigError, match="SmolVLM2 baseline has no adapter"):
        get_preset("smolvlm2").replace(readout=ReadoutConfig())
    assert get_preset("paper").readout is None and PolicyConfig().readout is None  # not the paper's
