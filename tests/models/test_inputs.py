"""The policy's input checks: non-finite values are found wherever they are, in every dtype."""

import pytest
import torch

from tvfdit.models.inputs import ObservationError, check_finite


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32])
@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_check_finite_names_the_first_bad_element(dtype, bad):
    x = torch.randn(2, 3, 3, 49, 40).to(dtype)
    x[1, 2, 0, 5, 7] = bad
    x[1, 2, 1, 0, 0] = bad
    with pytest.raises(
        ObservationError, match=r"feats contains NaN or inf \(first at index \[1, 2, 0, 5, 7\]\)"
    ):
        check_finite("feats", x)


def test_check_finite_opposite_infinities_are_caught():
    # inf + -inf sums to NaN, inf alone to inf: either way the sum is not finite
    x = torch.zeros(10, dtype=torch.float16)
    x[3], x[6] = float("inf"), -float("inf")
    with pytest.raises(ObservationError, match=r"\[3\]"):
        check_finite("x", x)


def test_check_finite_large_finite_values_are_not_an_error():
    check_finite("x", torch.full((8,), 3e38))  # their fp32 sum overflows: confirmed elementwise
    check_finite("x", torch.full((100_000,), 65504.0, dtype=torch.float16))  # fp16 max, summed in fp32


def test_check_finite_rejects_integers():
    with pytest.raises(ObservationError, match="floating-point"):
        check_finite("x", torch.zeros(3, dtype=torch.int64))
