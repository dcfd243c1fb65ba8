"""The adapter's attention maps are softmax(QK^T/sqrt(d)) of its own weights, computed by hand here, and
reading them leaves the policy's fused forward as it was."""

import dataclasses
import math

import pytest
import torch

from helpers import make_observation, shallow, unit_stats
from tvfdit.config import ConfigError, get_preset
from tvfdit.models import TVFDiTPolicy
from tvfdit.models.attention_maps import adapter_attention


@pytest.fixture(scope="module")
def small():
    """``tiny`` with a 2-block, 4-head adapter (P = 49 patches, 3 frames x 3 cameras, L = 16)."""
    cfg = shallow(get_preset("tiny"))
    cfg = cfg.replace(adapter=dataclasses.replace(cfg.adapter, layers=2))
    torch.manual_seed(0)
    policy = TVFDiTPolicy(cfg)
    policy.set_normalization(unit_stats(14))
    return policy.eval()


def _by_hand(policy, obs) -> list[torch.Tensor]:
    """Each block's (B, nh, L, N) softmax(QK^T/sqrt(d)), q and k from the layers' weights in plain torch."""
    a = policy.adapter
    text = policy.encode_prompts(obs["prompt"])
    img = a.image_tokens(a.project(policy.encode_images(obs["images"])))  # (B, N, D)
    x = a.txt_norm(a.txt_proj(text))  # (B, L, D)
    out = []
    for block in a.blocks:
        x = x + block.self_attn(block.norm1(x))
        h = block.norm2(x)
        attn = block.cross_attn
        nh, hd = attn.heads, attn.head_dim
        q = h @ attn.q.weight.T + attn.q.bias  # (B, L, D)
        k = img @ attn.k.weight.T + attn.k.bias  # (B, N, D)
        q = q.view(*q.shape[:2], nh, hd).permute(0, 2, 1, 3)  # (B, nh, L, hd)
        k = k.view(*k.shape[:2], nh, hd).permute(0, 2, 1, 3)  # (B, nh, N, hd)
        scores = torch.einsum("bhld,bhnd->bhln", q, k) / math.sqrt(hd)
        e = torch.exp(scores - scores.amax(-1, keepdim=True))
        out.append(e / e.sum(-1, keepdim=True))
        x = x + attn(h, context=img)
        x = x + block.mlp(block.norm3(x))
    return out


@torch.no_grad()
def test_maps_equal_a_hand_computation_and_rows_sum_to_one(small):
    obs = make_observation(small.config, batch=2, prompt="lift")
    maps = adapter_attention(small, obs)
    cfg = small.config
    assert maps.probs.shape == (2, 2, 4, 16, cfg.n_frames, 3, 49)  # (layers, B, nh, L, T, C, P)
    assert maps.grid == 7 and maps.cameras == cfg.cameras
    for j, want in enumerate(_by_hand(small, obs)):
        torch.testing.assert_close(maps.probs[j].flatten(-3), want, atol=1e-6, rtol=1e-5)
    sums = maps.probs.sum(dim=(-3, -2, -1))
    torch.testing.assert_close(sums, torch.ones_like(sums))
    # "lift 0" + EOS: 7 real tokens, then padding; the prompt's mean leaves the padding out
    assert maps.tokens[:7] == ["l", "i", "f", "t", " ", "0", "</s>"] and maps.tokens[7] == "<pad>"
    assert maps.mask[0].tolist() == [True] * 7 + [False] * 9
    torch.testing.assert_close(maps.prompt_mean()[0], maps.head_mean()[0, :7].mean(0))
    torch.testing.assert_close(maps.head_mean(0), maps.probs[0].mean(1))


@torch.no_grad()
def test_the_fused_forward_is_untouched(small):
    obs = make_observation(small.config, batch=1)
    before = small.condition(obs)
    adapter_attention(small, obs)
    assert all(not b.cross_attn._forward_hooks for b in small.adapter.blocks)  # the hooks are gone
    torch.testing.assert_close(small.condition(obs), before, atol=0, rtol=0)


def test_the_smolvlm2_baseline_has_no_adapter_to_explain():
    policy = TVFDiTPolicy(get_preset("smolvlm2-tiny"))
    with pytest.raises(ConfigError, match="has no adapter"):
        adapter_attention(policy, make_observation(policy.config, batch=1))
