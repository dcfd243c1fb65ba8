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
        assert torch.equal(block(x, block.modulation(c), block_kv), x)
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


def test_action_patch_groups_consecutive_actions_into_tokens():
    torch.manual_seed(0)
    cfg = ActionExpertConfig(width=64, heads=4, ffn=128, layers=2, time_embed_dim=32, action_patch=4)
    e = ActionExpert(cfg, 14, 32)
    assert e.pos_emb.shape == (8, 64) and e.action_in.in_features == 56 and e.final.linear.out_features == 56
    x, tau, cond = torch.randn(2, 32, 14), torch.rand(2), torch.randn(2, 10, 64)
    assert e(x, tau, cond=cond).shape == (2, 32, 14)
    # fresh blocks are the identity: with a non-zero output layer each token maps its own 4 actions to
    # their 4 velocities, so changing action 5 changes steps 4-7 (token 1) and nothing else
    torch.nn.init.normal_(e.final.linear.weight, std=0.1)
    y = x.clone()
    y[:, 5] += 1.0
    changed = (e(y, tau, cond=cond) - e(x, tau, cond=cond)).abs().amax(dim=(0, 2)) > 0
    assert changed.nonzero().flatten().tolist() == [4, 5, 6, 7]


def test_action_patch_must_divide_the_chunk():
    import dataclasses

    import pytest

    from tvfdit.config import ConfigError, get_preset

    cfg = get_preset("tiny")
    expert = dataclasses.replace(cfg.expert, action_patch=4)
    with pytest.raises(ConfigError, match=r"chunk_size=30 is not a multiple of expert\.action_patch=4"):
        cfg.replace(chunk_size=30, expert=expert)
    with pytest.raises(ValueError, match="not a multiple of action_patch=4"):
        _expert(action_patch=4)(torch.randn(1, 30, 14), torch.rand(1), cond=torch.randn(1, 3, 64))
