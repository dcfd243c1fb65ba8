"""Guided chunk continuation (real-time chunking) in ``tvfdit.flow``: the mask, the weight, the step."""

import math

import pytest
import torch

from tvfdit import flow
from tvfdit.config import ActionExpertConfig
from tvfdit.models.action_expert import ActionExpert

H, A = 16, 3


def _tiny_velocity(dtype=torch.float32):
    """A small trained-looking expert over a fixed condition: ``velocity(x, tau, step)``."""
    torch.manual_seed(0)
    cfg = ActionExpertConfig(width=32, heads=2, ffn=64, layers=2, time_embed_dim=16)
    expert = ActionExpert(cfg, A, H).to(dtype)
    with torch.no_grad():
        for p in expert.parameters():
            p.add_(0.05 * torch.randn_like(p))
    cond = torch.randn(1, 5, 32, dtype=dtype)
    return lambda x, tau, step: expert(x.to(dtype), tau, cond=cond)


def test_prefix_weights_by_hand():
    w = flow.prefix_weights(8, delay=2, overlap=6)
    # rows 0, 1 frozen; rows 2..5: c = (6 - i) / (6 - 2 + 1) = 0.8, 0.6, 0.4, 0.2; rows 6, 7 none
    soft = [c * (math.exp(c) - 1) / (math.e - 1) for c in (0.8, 0.6, 0.4, 0.2)]
    assert torch.allclose(w, torch.tensor([1.0, 1.0, *soft, 0.0, 0.0]))
    assert soft == sorted(soft, reverse=True) and 0 < soft[-1] < soft[0] < 1
    assert torch.equal(flow.prefix_weights(5, delay=9, overlap=3), torch.tensor([1.0, 1, 1, 0, 0]))
    assert torch.equal(flow.prefix_weights(4, delay=0, overlap=0), torch.zeros(4))
    with pytest.raises(ValueError, match="overlap"):
        flow.prefix_weights(4, delay=1, overlap=5)


def test_guidance_weight_is_the_clipped_pigdm_weight():
    # (1 - s) / (s r2) with s = 1 - tau and r2 = (1 - s)^2 / (s^2 + (1 - s)^2)
    assert flow.guidance_weight(0.5, 5.0) == pytest.approx(2.0)  # s = 0.5: 0.5 / (0.5 * 0.5)
    s = 0.3
    expected = (1 - s) / (s * ((1 - s) ** 2 / (s**2 + (1 - s) ** 2)))
    assert flow.guidance_weight(1 - s, 50.0) == pytest.approx(expected)
    assert flow.guidance_weight(1.0, 5.0) == 5.0  # pure noise: infinite, clipped
    assert flow.guidance_weight(0.1, 5.0) == 5.0  # 9.1 clipped
    assert flow.guidance_weight(0.5, 0.0) == 0.0


def test_zero_guidance_is_the_plain_sampler_bit_for_bit():
    velocity = _tiny_velocity()
    noise = torch.randn(1, H, A, generator=torch.Generator().manual_seed(1))
    target = torch.randn(1, H, A)
    weights = flow.prefix_weights(H, 3, 10)
    with torch.no_grad():
        plain = flow.euler_sample(velocity, noise, 10)
        zero = flow.guided_euler_sample(velocity, noise, 10, target, weights, max_guidance=0.0)
        no_mask = flow.guided_euler_sample(velocity, noise, 10, target, torch.zeros(H), 5.0)
        guided = flow.guided_euler_sample(velocity, noise, 10, target, weights, 5.0)
    assert torch.equal(zero, plain) and torch.equal(no_mask, plain)
    assert not torch.allclose(guided, plain)


def test_gradient_against_finite_differences():
    """``guided_velocity - v`` is the gradient of 1/2 sum W (Y - A_hat(x))^2 (weight 1)."""
    velocity = _tiny_velocity(torch.float64)
    g = torch.Generator().manual_seed(2)
    x = torch.randn(1, H, A, generator=g, dtype=torch.float64)
    target = torch.randn(1, H, A, generator=g, dtype=torch.float64)
    weights = flow.prefix_weights(H, 3, 10).double()
    tau = torch.full((1,), 0.6)

    def loss(x):
        clean = x - 0.6 * velocity(x, tau, 0)
        return 0.5 * (weights[None, :, None] * (target - clean) ** 2).sum()

    with torch.no_grad():
        v = velocity(x, tau, 0)
        guided = flow.guided_velocity(velocity, x, tau, 0, target, weights, 1.0)
        numeric = torch.zeros_like(x)
        eps = 1e-6
        for idx in [(0, 0, 0), (0, 2, 1), (0, 5, 2), (0, 9, 0), (0, 12, 1)]:
            dx = torch.zeros_like(x)
            dx[idx] = eps
            numeric[idx] = (loss(x + dx) - loss(x - dx)) / (2 * eps)
    for idx in [(0, 0, 0), (0, 2, 1), (0, 5, 2), (0, 9, 0), (0, 12, 1)]:
        assert (guided - v)[idx].item() == pytest.approx(numeric[idx].item(), rel=1e-5, abs=1e-8)
    assert (guided - v).abs().sum() > 0


def test_large_guidance_reproduces_the_frozen_prefix():
    velocity = _tiny_velocity()
    noise = torch.randn(1, H, A, generator=torch.Generator().manual_seed(3))
    target = 0.8 * torch.rand(1, H, A, generator=torch.Generator().manual_seed(4)) - 0.4
    weights = flow.prefix_weights(H, delay=4, overlap=10)
    with torch.no_grad():
        plain = flow.euler_sample(velocity, noise, 10)
        guided = flow.guided_euler_sample(velocity, noise, 10, target, weights, max_guidance=10.0)
    before = (plain[:, :4] - target[:, :4]).abs().max()
    after = (guided[:, :4] - target[:, :4]).abs().max()
    assert after < 0.02 < before  # frozen rows reproduced; unguided they are not
    assert (guided[:, 4:10] - target[:, 4:10]).abs().mean() < (plain[:, 4:10] - target[:, 4:10]).abs().mean()


def test_guidance_refuses_inference_mode():
    velocity = _tiny_velocity()
    x = torch.randn(1, H, A)
    with torch.inference_mode(), pytest.raises(RuntimeError, match="no_grad"):
        flow.guided_velocity(velocity, x, torch.ones(1), 0, x, torch.ones(H), 1.0)


def test_chunk_prefix_checks_and_pads():
    prefix = flow.ChunkPrefix(torch.ones(1, 5, A), delay=2)
    target, weights = prefix.target_and_weights(8, lambda a: 2 * a)
    assert target.shape == (1, 8, A) and torch.equal(target[:, :5], 2 * torch.ones(1, 5, A))
    assert torch.equal(target[:, 5:], torch.zeros(1, 3, A))
    assert torch.equal(weights, flow.prefix_weights(8, 2, 5))
    with pytest.raises(ValueError, match="delay"):
        flow.ChunkPrefix(torch.ones(1, 5, A), delay=-1)
    with pytest.raises(ValueError, match="shape"):
        flow.ChunkPrefix(torch.ones(5, A), delay=0)
