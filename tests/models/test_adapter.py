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
