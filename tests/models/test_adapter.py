import pytest
import torch

from tvfdit.config import AdapterConfig
from tvfdit.models.adapter import Adapter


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
    out = a(vision, text)
    assert out.shape == (2, 7, 64)
    img = a.image_tokens(vision)
    assert img.shape == (2, 3 * 3 * 5, 64)
    # the same patch features from two cameras differ only by their camera embedding
    same = torch.randn(1, 1, 1, 5, 40).expand(1, 1, 3, 5, 40)
    tok = a.image_tokens(same).view(1, 3, 5, 64)
    assert torch.allclose(tok[0, 1] - tok[0, 0], (a.camera_emb[1] - a.camera_emb[0]).expand(5, 64), atol=1e-5)


def test_adapter_output_depends_on_images():
    torch.manual_seed(0)
    a = Adapter(AdapterConfig(width=64, heads=4, ffn=128, layers=2), 40, 24, 3, 3)
    text = torch.randn(1, 7, 24)
    o1 = a(torch.randn(1, 3, 3, 5, 40), text)
    o2 = a(torch.randn(1, 3, 3, 5, 40), text)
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
    same = torch.allclose(a(vision, text), a(shuffled, text), atol=1e-5)
    assert same is not patch_position
    assert "patch_pos" not in a.state_dict()  # rebuilt from the config: checkpoints keep their keys
