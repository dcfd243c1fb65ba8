import torch

from tvfdit.config import ActionExpertConfig
from tvfdit.models.action_expert import ActionExpert


def _expert(**kw):
    torch.manual_seed(0)
    return ActionExpert(
        ActionExpertConfig(width=64, heads=4, ffn=128, layers=4, time_embed_dim=32, **kw), 14, 32
    )


def test_shapes_and_cross_blocks():
    e = _expert()
    assert [b.cross_attn is not None for b in e.blocks] == [True, False, True, False]
    v = e(torch.randn(2, 32, 14), torch.rand(2), cond=torch.randn(2, 10, 64))
    assert v.shape == (2, 32, 14)


def test_fresh_adaln_zero_block_is_identity():
    e = _expert()
    x, c, cond = torch.randn(2, 32, 64), torch.randn(2, 64), torch.randn(2, 10, 64)
    kv = e.precompute_kv(cond)
    for block, block_kv in zip(e.blocks, kv):
        assert torch.equal(block(x, c, block_kv), x)
    # and a fresh expert predicts zero velocity
    assert torch.equal(e(torch.randn(2, 32, 14), torch.rand(2), cond=cond), torch.zeros(2, 32, 14))


def test_trained_block_is_not_identity_and_uses_condition():
    e = _expert()
    for p in e.parameters():  # perturb everything, as training would
        torch.nn.init.normal_(p, std=0.05) if p.ndim > 1 else None
    x, tau = torch.randn(2, 32, 14), torch.rand(2)
    c1, c2 = torch.randn(2, 10, 64), torch.randn(2, 10, 64)
    v1, v2 = e(x, tau, cond=c1), e(x, tau, cond=c2)
    assert not torch.allclose(v1, v2)  # the condition enters through cross-attention
    assert torch.allclose(e(x, tau, kv=e.precompute_kv(c1)), v1, atol=1e-6)
