import numpy as np
import pytest
import torch

from tvfdit.normalize import MissingStatisticError, bounds_from_stats, normalize, unnormalize


def test_soft_minmax_by_hand():
    low, high = bounds_from_stats({"min": [0.0, -2.0], "max": [10.0, 2.0]}, margin=0.01)
    # m = 1% of the range + 1e-6
    assert torch.allclose(low, torch.tensor([-0.1 - 1e-6, -2.04 - 1e-6]))
    assert torch.allclose(high, torch.tensor([10.1 + 1e-6, 2.04 + 1e-6]))
    y = normalize(torch.tensor([[0.0, 2.0], [10.0, -2.0]]), low, high)
    # 0 in [-0.1, 10.1] -> -1 + 2 * 0.1 / 10.2; 2 in [-2.04, 2.04] -> 2 * 4.04 / 4.08 - 1
    assert torch.allclose(
        y, torch.tensor([[-1 + 0.2 / 10.2, 4.04 / 2.04 - 1], [1 - 0.2 / 10.2, 1 - 4.04 / 2.04]]), atol=1e-5
    )


def test_round_trip_and_no_clipping():
    stats = {"min": np.array([-1.0, 0.0, 5.0]), "max": np.array([1.0, 3.0, 5.0])}  # last dim constant
    low, high = bounds_from_stats(stats)
    x = torch.tensor([[-5.0, 1.0, 5.0], [0.3, 30.0, 5.0]])
    y = normalize(x, low, high)
    assert torch.isfinite(y).all()
    assert y[0, 0] < -1  # outside the range stays outside: no clipping
    assert torch.allclose(unnormalize(y, low, high), x, atol=1e-5)


def test_quantile_mode_and_missing_statistic():
    low, high = bounds_from_stats({"q01": [0.0], "q99": [1.0]}, mode="quantile", margin=0.0)
    assert torch.allclose(low, torch.tensor([-1e-6])) and torch.allclose(high, torch.tensor([1 + 1e-6]))
    with pytest.raises(MissingStatisticError, match="q01"):
        bounds_from_stats({"min": [0.0], "max": [1.0]}, mode="quantile")
    with pytest.raises(ValueError, match="NaN"):
        bounds_from_stats({"min": [float("nan")], "max": [1.0]})
