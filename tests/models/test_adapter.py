import pytest
import torch

from tvfdit.config import AdapterConfig
from tvfdit.models.adapter import Adapter


def _plain(a, vision, text):
    """The adapter's output over all the image tokens of ``vision`` (B, T, C, P, Dv)."""
    return a(text, a.image_kv(a.project(vision)))


def test_adapter_shapes_and_embeddings():
    torch.manual_seed(0)
    a = Adapter(
        AdapterConfig(width=64, heads=4, ffn=128, layers=2),
        vision_dim=40,
        text_dim=24,
        n_cameras=3,
        n_frames=3,
    )
    vision = torch.randn(2, 3, 3, 5, 40)  # (B, T, C, P, Dv)
    text = torch.randn(2, 7, 24)  # (B, L, Dt)
    out = _plain(a, vision, text)
    assert out.shape == (2, 7, 64)
    img = a.image_tokens(a.project(vision))
    assert img.shape == (2, 3 * 3 * 5, 64)
    # the same patch features from two cameras differ only by their camera embedding
    same = torch.randn(1, 1, 1, 5, 40).expand(1, 1, 3, 5, 40)
    tok = a.image_tokens(a.project(same)).view(1, 3, 5, 64)
    assert torch.allclose(tok[0, 1] - tok[0, 0], (a.camera_emb[1] - a.camera_emb[0]).expand(5, 64), atol=1e-5)


def test_adapter_output_depends_on_images():
    torch.manual_seed(0)
    a = Adapter(AdapterConfig(width=64, heads=4, ffn=128, layers=2), 40, 24, 3, 3)
    text = torch.randn(1, 7, 24)
    o1 = _plain(a, torch.randn(1, 3, 3, 5, 40), text)
    o2 = _plain(a, torch.randn(1, 3, 3, 5, 40), text)
    assert not torch.allclose(o1, o2)


def test_patch_position_table_by_hand():
    from tvfdit.models.adapter import patch_position_table

    t = patch_position_table(9, 8)  # 3x3 grid, 2 frequencies per axis: 1 and 1/100 cycles over it
    assert t.shape == (9, 8)
    torch.testing.assert_close(t[0], torch.tensor([0.0, 0, 1, 1, 0, 0, 1, 1]))  # row 0, col 0
    a1, a2 = 2 * torch.pi / 3, 2 * torch.pi / 3 / 100  # one patch along the grid
    row1 = torch.tensor([a1, a2]).sin().tolist() + torch.tensor([a1, a2]).cos().tolist()
    torch.testing.assert_close(t[3], torch.tensor([*row1, 0.0, 0, 1, 1]))  # row 1, col 0
    torch.testing.assert_close(t[1], torch.tensor([0.0, 0, 1, 1, *row1]))  # row 0, col 1
    assert len({tuple(r.tolist()) for r in t}) == 9  # every patch its own code
    with pytest.raises(ValueError, match="square grid"):
        patch_position_table(10, 8)
    with pytest.raises(ValueError, match="square grid"):
        patch_position_table(0, 8)  # an adapter built without its patch count


@pytest.mark.parametrize("patch_position", [False, True])
def test_patch_position_breaks_patch_permutation_invariance(patch_position):
    """Cross-attention alone cannot tell where a patch is: shuffling an image's patches leaves the
    output unchanged unless the patch positions are embedded."""
    torch.manual_seed(0)
    cfg = AdapterConfig(width=64, heads=4, ffn=128, layers=2, patch_position=patch_position)
    a = Adapter(cfg, 40, 24, n_cameras=3, n_frames=3, num_patches=9)
    vision, text = torch.randn(1, 3, 3, 9, 40), torch.randn(1, 7, 24)
    shuffled = vision[:, :, :, torch.randperm(9)]
    same = torch.allclose(_plain(a, vision, text), _plain(a, shuffled, text), atol=1e-5)
    assert same is not patch_position
    assert "patch_pos" not in a.state_dict()  # rebuilt from the config: checkpoints keep their keys


@pytest.mark.parametrize("patch_position", [False, True])
def test_frame_kv_completed_for_their_slots_equal_the_image_tokens_kv(patch_position):
    """Keys/values assembled from per-frame shares (frames moved to other slots, cameras mixed) equal
    those of the projected image tokens, and so does the adapter's output."""
    torch.manual_seed(0)
    cfg = AdapterConfig(width=64, heads=4, ffn=128, layers=3, patch_position=patch_position)
    a = Adapter(cfg, vision_dim=40, text_dim=24, n_cameras=3, n_frames=3, num_patches=4)
    with torch.no_grad():  # non-zero biases and frame embeddings, so a slot's share matters
        for block in a.blocks:
            block.cross_attn.k.bias.normal_()
            block.cross_attn.v.bias.normal_()
        a.frame_emb.normal_()
    vision = torch.randn(1, 3, 3, 4, 40)  # (B, T, C, P, Dv)
    text = torch.randn(1, 7, 24)
    frames = vision[0].reshape(9, 4, 40)  # frame-major: slot, then camera
    cams = [i % 3 for i in range(9)]
    # each frame's share computed in another batch than the one it is used in
    shares = [
        [(k[0], v[0]) for k, v in a.frame_kv(a.project(frames[i : i + 1]), [cams[i]])] for i in range(9)
    ]
    kv = a.history_kv(shares, [i // 3 for i in range(9)])
    ref = [block.cross_attn.kv(a.image_tokens(a.project(vision))) for block in a.blocks]
    assert len(kv) == 3
    for (k, v), (rk, rv) in zip(kv, ref):
        assert k.shape == rk.shape == (1, 4, 36, 16)
        torch.testing.assert_close(k, rk, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(v, rv, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(a(text, kv), _plain(a, vision, text), atol=1e-5, rtol=1e-5)
    # the slot matters: the same shares placed one slot later give other keys
    moved = a.history_kv(shares, [min(i // 3 + 1, 2) for i in range(9)])
    assert not torch.allclose(moved[0][0], kv[0][0])


def test_frame_kv_checks_the_patch_grid():
    a = Adapter(AdapterConfig(width=64, heads=4, ffn=128, layers=1, patch_position=True), 40, 24, 3, 3, 4)
    with pytest.raises(ValueError, match="patch positions are for 4 patches, got 9"):
        a.frame_kv(a.project(torch.randn(2, 9, 40)), [0, 1])
