import pytest
import torch
from torch import nn

from tvfdit.train.ema import EMA
from tvfdit.train.flat import FlatParameters


def _model(seed: int = 0) -> nn.Module:
    torch.manual_seed(seed)
    m = nn.Sequential(nn.Linear(5, 7), nn.LayerNorm(7), nn.Linear(7, 3))
    m[1].bias.requires_grad_(False)  # a frozen parameter stays out of the buffer
    return m


def _trainable(m: nn.Module) -> list[nn.Parameter]:
    return [p for p in m.parameters() if p.requires_grad]


def _loss(m: nn.Module, i: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(i)
    return (m(torch.randn(4, 5, generator=g)) * 30).pow(2).mean()  # large: clipping is active


def test_flat_update_matches_the_per_parameter_one():
    ref, flat_m = _model(), _model()
    opt_ref = torch.optim.AdamW(_trainable(ref), lr=1e-2, weight_decay=0.1)
    flat = FlatParameters(_trainable(flat_m))
    opt = torch.optim.AdamW([flat.param], lr=1e-2, weight_decay=0.1)
    assert flat.data.numel() == sum(p.numel() for p in _trainable(ref))
    for i in range(6):
        _loss(ref, i).backward()
        norm_ref = nn.utils.clip_grad_norm_(_trainable(ref), 1.0)
        opt_ref.step()
        opt_ref.zero_grad()
        _loss(flat_m, i).backward()
        flat.sync_grads()
        norm = flat.clip_grad_norm_(1.0)
        opt.step()
        flat.zero_grad()
        assert norm_ref > 1.0 and torch.allclose(norm, norm_ref, rtol=1e-6)
    for a, b in zip(ref.parameters(), flat_m.parameters()):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-7)
    # the model's parameters are the buffer: the optimizer's in-place update is what forward sees
    w = flat_m[0].weight
    assert w.data_ptr() == flat.data.data_ptr() and w.grad.data_ptr() == flat.grad.data_ptr()
    assert not flat.grad.any()


def test_optimizer_state_keeps_the_per_parameter_layout():
    ref, flat_m = _model(), _model()
    opt_ref = torch.optim.AdamW(_trainable(ref), lr=1e-2, betas=(0.8, 0.95))
    flat = FlatParameters(_trainable(flat_m))
    opt = torch.optim.AdamW([flat.param], lr=1e-2, betas=(0.8, 0.95))
    for m, o in ((ref, opt_ref), (flat_m, opt)):
        for i in range(3):
            _loss(m, i).backward()
            o.step()
            o.zero_grad(set_to_none=False)
    want, got = opt_ref.state_dict(), flat.per_param_state(opt.state_dict())
    assert want["param_groups"] == got["param_groups"]
    assert sorted(want["state"]) == sorted(got["state"]) == [0, 1, 2, 3, 4]
    for i, st in want["state"].items():
        assert st.keys() == got["state"][i].keys()
        for k, v in st.items():
            torch.testing.assert_close(got["state"][i][k], v, rtol=1e-6, atol=1e-9)
    # a per-parameter state (an older checkpoint, or this one) loads back into the flat optimizer
    opt2 = torch.optim.AdamW([FlatParameters(_trainable(_model())).param], lr=5.0)
    opt2.load_state_dict(flat.flat_state(want))
    assert opt2.param_groups[0]["lr"] == 1e-2 and opt2.param_groups[0]["betas"] == (0.8, 0.95)
    torch.testing.assert_close(
        opt2.state_dict()["state"][0]["exp_avg"], opt.state_dict()["state"][0]["exp_avg"]
    )
    with pytest.raises(ValueError, match="one group of 5 parameters"):
        flat.flat_state({"state": {}, "param_groups": [{"params": [0, 1]}]})


def test_a_replaced_gradient_is_copied_back_and_moved_weights_are_an_error():
    m = _model()
    flat = FlatParameters(_trainable(m))
    m[0].weight.grad = torch.full_like(m[0].weight, 2.0)  # no longer a view of the buffer
    m[2].bias.grad = None
    flat.sync_grads()
    assert m[0].weight.grad.data_ptr() == flat.grad.data_ptr()
    assert flat.grad[: m[0].weight.numel()].eq(2.0).all() and m[2].bias.grad is not None
    assert float(flat.grad.sum()) == 2.0 * m[0].weight.numel()
    m[2].weight.data = m[2].weight.data.clone()
    with pytest.raises(RuntimeError, match="no longer lives in the flat buffer"):
        flat.sync_grads()
    with pytest.raises(ValueError, match="one dtype"):
        FlatParameters([nn.Parameter(torch.zeros(2)), nn.Parameter(torch.zeros(2, dtype=torch.float64))])


def test_ema_over_the_flat_buffer_equals_the_per_tensor_ema():
    ref, flat_m = _model(), _model()
    flat = FlatParameters(_trainable(flat_m))
    e_ref, e_flat = EMA(ref, 0.9), EMA(flat_m, 0.9, flat)
    for i in range(4):
        with torch.no_grad():
            for a, b in zip(_trainable(ref), _trainable(flat_m)):
                a.add_(float(i + 1))
                b.add_(float(i + 1))
        e_ref.update(ref)
        e_flat.update(flat_m)
    sd_ref, sd_flat = e_ref.state_dict(), e_flat.state_dict()
    assert sd_ref.keys() == sd_flat.keys()
    for k in sd_ref:
        torch.testing.assert_close(sd_flat[k], sd_ref[k])
    with pytest.raises(ValueError, match="not the model's trainable parameters"):
        EMA(_model(), 0.9, flat)
