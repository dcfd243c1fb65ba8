"""The pretrained-loading path, with weights the tests save themselves (no network)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import huggingface_hub.constants
import pytest
import torch
from safetensors.torch import save_file

from helpers import make_observation, unit_stats
from tvfdit.config import get_preset
from tvfdit.encoders import DinoV3Encoder, HFTokenizer, PretrainedWeightsError
from tvfdit.encoders.siglip2 import siglip_config
from tvfdit.models import TVFDiTPolicy


def _save_timm_repo(cfg, path: Path) -> dict[str, torch.Tensor]:
    """A DINOv3 repo as timm publishes it: config.json + model.safetensors."""
    import timm

    torch.manual_seed(1)
    model = timm.create_model(
        cfg.model_name, pretrained=False, img_size=cfg.image_size, num_classes=0, **dict(cfg.model_kwargs)
    )
    state = {k: v.contiguous() for k, v in model.state_dict().items()}
    path.mkdir(parents=True)
    save_file(state, str(path / "model.safetensors"))
    (path / "config.json").write_text(json.dumps({"architecture": cfg.model_name, "num_classes": 0}))
    return state


def _save_siglip_repo(cfg, path: Path) -> dict[str, torch.Tensor]:
    """A SigLIP repo as transformers saves it, with a small word-level tokenizer."""
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast, SiglipModel

    torch.manual_seed(2)
    model = SiglipModel(siglip_config(cfg))
    model.save_pretrained(str(path))
    words = ["<pad>", "</s>", "<unk>", "pick", "up", "the", "cube", "insert", "peg"]
    tk = Tokenizer(models.WordLevel({w: i for i, w in enumerate(words)}, unk_token="<unk>"))
    tk.pre_tokenizer = pre_tokenizers.Whitespace()
    fast = PreTrainedTokenizerFast(
        tokenizer_object=tk, pad_token="<pad>", eos_token="</s>", unk_token="<unk>"
    )
    fast.save_pretrained(str(path))
    return model.state_dict()


def _hub_cache_repo(cache: Path, repo_id: str) -> Path:
    """The snapshot folder of ``repo_id`` in the Hugging Face cache layout."""
    folder = cache / ("models--" + repo_id.replace("/", "--"))
    commit = "0123456789abcdef0123456789abcdef01234567"
    (folder / "refs").mkdir(parents=True)
    (folder / "refs" / "main").write_text(commit)
    return folder / "snapshots" / commit


@pytest.fixture()
def offline_cache(tmp_path, monkeypatch):
    cache = tmp_path / "hf-cache"
    cache.mkdir()
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_CACHE", str(cache))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    return cache


def test_dinov3_loads_from_local_directory(tmp_path):
    cfg = dataclasses.replace(get_preset("tiny").encoder.dinov3, hub_id=str(tmp_path / "dinov3"))
    saved = _save_timm_repo(cfg, tmp_path / "dinov3")
    enc = DinoV3Encoder(cfg, weights="pretrained")
    for name, value in enc.model.state_dict().items():
        assert torch.equal(value, saved[name]), name
    assert all(not p.requires_grad for p in enc.parameters())


def test_policy_loads_pretrained_from_hub_cache_offline_and_round_trips(tmp_path, offline_cache):
    tiny = get_preset("tiny", weights="pretrained")
    dino_cfg = dataclasses.replace(tiny.encoder.dinov3, hub_id="timm/tiny-dinov3-test")
    sig_cfg = dataclasses.replace(tiny.encoder.siglip2, hub_id="google/tiny-siglip2-test")
    dino_state = _save_timm_repo(dino_cfg, _hub_cache_repo(offline_cache, dino_cfg.hub_id))
    sig_state = _save_siglip_repo(sig_cfg, _hub_cache_repo(offline_cache, sig_cfg.hub_id))
    cfg = tiny.replace(encoder=dataclasses.replace(tiny.encoder, dinov3=dino_cfg, siglip2=sig_cfg))

    policy = TVFDiTPolicy(cfg).eval()
    enc = policy.encoders
    assert torch.equal(enc.dinov3.model.patch_embed.proj.weight, dino_state["patch_embed.proj.weight"])
    key = "text_model.embeddings.token_embedding.weight"
    assert torch.equal(enc.siglip2_text.model.embeddings.token_embedding.weight, sig_state[key])
    assert isinstance(enc.siglip2_text.tokenizer, HFTokenizer)
    ids = enc.siglip2_text.tokenizer(["pick up the cube"])["input_ids"][0]
    assert ids[:4].tolist() == [3, 4, 5, 6] and ids[4:].tolist() == [0] * 12  # padded to text_length

    policy.set_normalization(unit_stats(14))
    obs = make_observation(cfg)
    obs["prompt"] = ["pick up the cube", "insert the peg"]
    before = policy.sample_actions(obs, generator=torch.Generator().manual_seed(0))
    ckpt = policy.save_pretrained(tmp_path / "ckpt")
    loaded = TVFDiTPolicy.from_pretrained(ckpt)  # offline, from the checkpoint alone
    assert isinstance(loaded.encoders.siglip2_text.tokenizer, HFTokenizer)
    assert loaded.config.encoder.weights == "pretrained"
    assert torch.equal(loaded.sample_actions(obs, generator=torch.Generator().manual_seed(0)), before)


def test_pretrained_offline_without_cache_is_a_clear_error(offline_cache):
    cfg = get_preset("tiny", weights="pretrained")
    with pytest.raises(PretrainedWeightsError) as info:
        TVFDiTPolicy(cfg)
    msg = str(info.value)
    assert "timm/vit_small_patch16_dinov3.lvd1689m" in msg and "HF_HUB_OFFLINE" in msg
    assert "hf download" in msg and "weights='random'" in msg


def test_pretrained_without_network_is_a_clear_error(monkeypatch, tmp_path):
    import huggingface_hub

    def no_network(*args, **kwargs):
        raise OSError("Name or service not known")

    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    monkeypatch.setattr(huggingface_hub, "snapshot_download", no_network)
    cfg = get_preset("tiny", weights="pretrained")
    with pytest.raises(PretrainedWeightsError, match=r"Name or service not known(.|\n)*weights='random'"):
        TVFDiTPolicy(cfg)


def test_missing_local_directory_is_named(tmp_path):
    cfg = dataclasses.replace(get_preset("tiny").encoder.dinov3, hub_id=str(tmp_path / "nope"))
    with pytest.raises(PretrainedWeightsError, match="does not exist"):
        DinoV3Encoder(cfg, weights="pretrained")
