import torch
import torch.nn.functional as F

from tvfdit.layers import Attention, GatedRMSNorm, LeakyGELU, RMSNorm, modulate, timestep_embedding


def test_leaky_gelu_by_hand():
    x = torch.tensor([-3.0, 0.0, 2.0])
    assert torch.allclose(LeakyGELU(0.01)(x), F.gelu(x) + 0.01 * x)
    assert LeakyGELU(0.01)(torch.tensor([-10.0])).item() < 0  # leaks where GELU is ~0


def test_rmsnorm_and_gate_bound():
    x = torch.tensor([[3.0, 4.0]])
    y = RMSNorm(2)(x)
    assert torch.allclose(y, x / (12.5**0.5), atol=1e-5)
    g = GatedRMSNorm(2)
    with torch.no_grad():
        g.gate.weight.fill_(5.0)
    big = g(torch.tensor([[1e4, 1e4]]))
    # the gate can only damp: |GatedRMS(x)| <= |RMSNorm(x)|
    assert (big.abs() <= g.norm(torch.tensor([[1e4, 1e4]])).abs() + 1e-6).all()


def test_attention_matches_reference_and_precomputed_kv():
    torch.manual_seed(0)
    attn = Attention(16, 4, context_dim=8)
    x, ctx = torch.randn(2, 5, 16), torch.randn(2, 7, 8)
    out = attn(x, context=ctx)
    q = attn.q(x).view(2, 5, 4, 4).transpose(1, 2)
    k = attn.k(ctx).view(2, 7, 4, 4).transpose(1, 2)
    v = attn.v(ctx).view(2, 7, 4, 4).transpose(1, 2)
    ref = torch.softmax(q @ k.transpose(-1, -2) / 2.0, dim=-1) @ v
    ref = attn.proj(ref.transpose(1, 2).reshape(2, 5, 16))
    assert torch.allclose(out, ref, atol=1e-5)
    assert torch.allclose(attn(x, kv=attn.kv(ctx)), out, atol=1e-6)
    # padding keys are ignored
    pad = torch.zeros(2, 7, dtype=torch.bool)
    pad[:, 5:] = True
    assert torch.allclose(attn(x, context=ctx, key_padding_mask=pad), attn(x, context=ctx[:, :5]), atol=1e-5)


def test_modulate_and_time_embedding():
    x = torch.ones(1, 2, 3)
    assert torch.allclose(
        modulate(x, torch.full((1, 3), 2.0), torch.full((1, 3), 1.0)), torch.full((1, 2, 3), 4.0)
    )
    e = timestep_embedding(torch.tensor([0.0, 0.5]), 8)
    assert e.shape == (2, 8)
    assert torch.allclose(e[0], torch.tensor([1.0] * 4 + [0.0] * 4))
    assert not torch.allclose(e[0], e[1])
