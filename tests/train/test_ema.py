"""EMA against hand-computed values; weights swapped in and restored; state round trip."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from tvfdit.train.ema import EMA


def _model(w: float) -> nn.Module:
    m = nn.Linear(1, 1, bias=False)
    frozen = nn.Linear(1, 1, bias=False).requires_grad_(False)
    with torch.no_grad():
        m.weight.fill_(w)
        frozen.weight.fill_(5.0)
    return nn.ModuleDict({"trained": m, "frozen": frozen})


def test_ema_matches_hand_computed_values():
    model = _model(1.0)
    ema = EMA(model, decay=0.9)
    assert set(ema.shadow) == {"trained.weight"}  # frozen parameters are not tracked
    for w, want in (
        (2.0, 0.9 * 1.0 + 0.1 * 2.0),
        (3.0, 0.9 * 1.1 + 0.1 * 3.0),
        (3.0, 0.9 * 1.29 + 0.1 * 3.0),
    ):
        with torch.no_grad():
            model["trained"].weight.fill_(w)
        ema.update(model)
        assert ema.shadow["trained.weight"].item() == pytest.approx(want, abs=1e-6)
    assert ema.num_updates == 3


def test_applied_swaps_in_the_ema_weights_and_restores():
    model = _model(1.0)
    ema = EMA(model, decay=0.5)
    with torch.no_grad():
        model["trained"].weight.fill_(3.0)
    ema.update(model)  # 0.5 * 1 + 0.5 * 3 = 2
    with ema.applied(model):
        assert model["trained"].weight.item() == pytest.approx(2.0)
    assert model["trained"].weight.item() == pytest.approx(3.0)


def test_state_dict_round_trip_and_mismatch():
    model = _model(1.0)
    ema = EMA(model, decay=0.99)
    with torch.no_grad():
        model["trained"].weight.fill_(2.0)
    ema.update(model)
    other = EMA(_model(0.0), decay=0.5)
    other.load_state_dict(ema.state_dict())
    assert other.decay == 0.99 and other.num_updates == 1
    assert torch.equal(other.shadow["trained.weight"], ema.shadow["trained.weight"])
    with pytest.raises(ValueError, match="does not match"):
        EMA(nn.Linear(2, 2), 0.9).load_state_dict(ema.state_dict())
    with pytest.raises(ValueError, match="decay"):
        EMA(model, 1.0)
