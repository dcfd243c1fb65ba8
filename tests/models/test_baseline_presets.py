"""The CPU-sized baselines: each keeps its family's architecture (only smaller), builds with random
weights, and runs a forward pass, a loss and a sampled chunk on a tiny batch."""

import pytest
import torch

from helpers import make_observation, unit_stats
from tvfdit.config import default_weights, get_preset
from tvfdit.models import TVFDiTPolicy

TINY_BASELINES = {"smolvlm2-tiny": "smolvlm2", "dinov3-smollm2-tiny": "dinov3-smollm2"}


def _towers(cfg) -> dict:
    enc = cfg.encoder
    return {k: getattr(enc, k) for k in ("dinov3", "siglip2", "smollm2", "smolvlm2")}


@pytest.mark.parametrize(("small", "full"), TINY_BASELINES.items())
def test_a_tiny_baseline_is_its_family_made_smaller(small, full):
    s, f = get_preset(small), get_preset(full)
    assert {k for k, v in _towers(s).items() if v} == {k for k, v in _towers(f).items() if v}
    assert s.encoder.per_frame_features == f.encoder.per_frame_features
    assert (s.cameras, s.n_frames, s.chunk_size, s.action_dim) == (
        f.cameras,
        f.n_frames,
        f.chunk_size,
        f.action_dim,
    )
    assert s.expert.cross_blocks and s.expert.layers < f.expert.layers and s.expert.width < f.expert.width
    for name, sub in _towers(s).items():
        if sub is None:
            continue
        big = _towers(f)[name]
        assert sub.hub_id == big.hub_id  # the same model family; only the sizes differ
        if name == "smolvlm2":
            assert (sub.patch_size, sub.scale_factor) == (big.patch_size, big.scale_factor)
            assert sub.text_heads // sub.text_kv_heads == big.text_heads // big.text_kv_heads  # GQA 3:1
            assert sub.text_width // sub.text_heads == big.text_width // big.text_heads  # 64-wide heads
            assert sub.text_layers < big.text_layers and sub.vision_layers < big.vision_layers
            assert sub.image_size < big.image_size
        if name == "smollm2":
            assert sub.heads // sub.kv_heads == big.heads // big.kv_heads
            assert sub.width // sub.heads == big.width // big.heads and sub.layers < big.layers
    assert default_weights(small) == "random" and default_weights(full) == "pretrained"


@pytest.mark.parametrize("name", TINY_BASELINES)
def test_a_tiny_baseline_trains_and_samples(name):
    cfg = get_preset(name)
    torch.manual_seed(0)
    policy = TVFDiTPolicy(cfg)
    policy.set_normalization(unit_stats(14))
    assert (policy.adapter is None) == (name == "smolvlm2-tiny")
    obs = make_observation(cfg, batch=2)
    batch = dict(obs, actions=torch.rand(2, 32, 14), action_pad=torch.zeros(2, 32, dtype=torch.bool))
    loss, metrics = policy.compute_loss(batch, generator=torch.Generator().manual_seed(0))
    assert loss.ndim == 0 and torch.isfinite(loss) and metrics["loss"] == pytest.approx(loss.item())
    loss.backward()
    trained = [p for p in policy.parameters() if p.requires_grad]
    assert trained and any(p.grad is not None and p.grad.abs().sum() > 0 for p in trained)
    assert not any(p.requires_grad for p in policy.encoders.parameters())  # the encoders stay frozen
    policy.eval()
    actions = policy.sample_actions(obs, generator=torch.Generator().manual_seed(0), num_steps=2)
    assert actions.shape == (2, 32, 14) and torch.isfinite(actions).all()
