import math

import pytest
import torch

from tvfdit import flow


def test_interpolation_and_target_by_hand():
    a = torch.tensor([[[1.0, 2.0]]])
    eps = torch.tensor([[[3.0, -1.0]]])
    tau = torch.tensor([0.25])
    x = flow.interpolate(a, eps, tau)
    # x = 0.25 * eps + 0.75 * a
    assert torch.allclose(x, torch.tensor([[[1.5, 1.25]]]))
    assert torch.allclose(flow.velocity_target(a, eps), torch.tensor([[[2.0, -3.0]]]))
    # tau = 1 is noise, tau = 0 is data
    assert torch.equal(flow.interpolate(a, eps, torch.ones(1)), eps)
    assert torch.equal(flow.interpolate(a, eps, torch.zeros(1)), a)


def test_time_sampling_matches_inverse_cdf_by_hand():
    tau = flow.sample_time(5, generator=torch.Generator().manual_seed(3))
    u = torch.rand(5, generator=torch.Generator().manual_seed(3))
    expected = u ** (1 / 1.5) * 0.999 + 0.001  # Beta(1.5, 1): CDF x^1.5
    assert torch.allclose(tau, expected)
    big = flow.sample_time(200_000, generator=torch.Generator().manual_seed(0))
    assert big.min() >= 0.001 and big.max() <= 1.0
    # mean of Beta(1.5, 1) is 0.6 -> 0.6 * 0.999 + 0.001
    assert abs(big.mean().item() - (0.6 * 0.999 + 0.001)) < 3e-3


@pytest.mark.parametrize("a,b", [(2.0, 3.0), (0.5, 0.7)])
def test_general_beta_moments(a, b):
    x = flow.sample_beta(200_000, a, b, generator=torch.Generator().manual_seed(1))
    mean = a / (a + b)
    var = a * b / ((a + b) ** 2 * (a + b + 1))
    assert abs(x.mean().item() - mean) < 4e-3
    assert abs(x.var().item() - var) < 2e-3
    assert x.min() >= 0 and x.max() <= 1


def test_same_generator_same_times():
    t1 = flow.sample_time(8, beta_b=2.0, generator=torch.Generator().manual_seed(7))
    t2 = flow.sample_time(8, beta_b=2.0, generator=torch.Generator().manual_seed(7))
    assert torch.equal(t1, t2)


def test_euler_lands_on_target_with_exact_velocity():
    target = torch.randn(3, 32, 14, generator=torch.Generator().manual_seed(0))
    noise = torch.randn(3, 32, 14, generator=torch.Generator().manual_seed(1))

    def exact(x, tau, step):  # point mass at target: eps - A = (x - A) / tau
        return (x - target) / tau[:, None, None]

    out = flow.euler_sample(exact, noise, num_steps=10)
    assert torch.allclose(out, target, atol=1e-5)


def test_euler_step_sizes():
    seen, steps = [], []

    def record(x, tau, step):
        seen.append(tau[0].item())
        steps.append(step)
        return torch.ones_like(x)

    out = flow.euler_sample(record, torch.zeros(1, 2, 1), num_steps=10)
    assert seen == pytest.approx([1.0 - 0.1 * i for i in range(10)])
    assert steps == list(range(10))  # the step index each call is for
    assert torch.allclose(out, torch.full((1, 2, 1), -1.0))  # 10 steps of dt = -0.1 with v = 1


def test_masked_mse_ignores_padding():
    pred = torch.zeros(1, 3, 2)
    target = torch.tensor([[[1.0, 1.0], [2.0, 2.0], [100.0, 100.0]]])
    pad = torch.tensor([[False, False, True]])
    assert math.isclose(flow.masked_mse(pred, target, pad).item(), (1 + 4) / 2)
    assert math.isclose(flow.masked_mse(pred, target).item(), (1 + 4 + 10000) / 3, rel_tol=1e-6)
