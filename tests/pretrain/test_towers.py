"""tvfdit.pretrain's towers after the ViT: SigLIP2's pair (sigmoid loss, phrases, regions) and
SmolLM2's text tower, written as the real checkpoints' folders and loaded by the policy's encoders."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from tvfdit.config import get_preset
from tvfdit.pretrain.kinds import KINDS
from tvfdit.pretrain.siglip import kind_shares, pool_regions, sigmoid_loss
from tvfdit.pretrain.text import PHRASES, ROLE_WORDS, corpus, frame_phrases, task_prompts, train_tokenizer


def test_sigmoid_loss_is_siglips_by_hand():
    img = torch.tensor([[3.0, 0.0], [0.0, 2.0]])  # normalised: e1, e2
    txt = torch.tensor([[1.0, 0.0], [1.0, 1.0], [0.0, -5.0]])  # e1, (e1 + e2) / sqrt 2, -e2
    positive = torch.tensor([[True, False, False], [False, True, False]])
    scale, bias = torch.tensor(math.log(4.0)), torch.tensor(-1.0)
    cos = [[1.0, 1 / math.sqrt(2), 0.0], [0.0, 1 / math.sqrt(2), -1.0]]
    z = [[1, -1, -1], [-1, 1, -1]]
    logsig = lambda v: -math.log1p(math.exp(-v))  # noqa: E731
    want = -sum(logsig(z[i][j] * (4.0 * cos[i][j] - 1.0)) for i in range(2) for j in range(3)) / 2
    assert sigmoid_loss(img, txt, positive, scale, bias).item() == pytest.approx(want, rel=1e-6)
    # a positive pair scored higher lowers the loss; the same pair as a negative raises it
    closer = txt.clone()
    closer[1] = torch.tensor([0.0, 1.0])
    assert sigmoid_loss(img, closer, positive, scale, bias) < sigmoid_loss(img, txt, positive, scale, bias)
    assert sigmoid_loss(img, closer, ~positive, scale, bias) > sigmoid_loss(img, txt, ~positive, scale, bias)


def test_phrases_name_kinds_never_roles_and_only_the_kinds_a_frame_shows():
    assert set(PHRASES) == set(KINDS[1:])  # every kind but the background has phrases
    for kind, phrases in PHRASES.items():
        for p in phrases:
            assert not any(w in p for w in ROLE_WORDS), f"{kind}: {p!r} names a role"
    assert "the third hole of the rack" in PHRASES["rack hole 3"]
    kinds = np.zeros((32, 32), np.uint8)
    kinds[:4, :4] = KINDS.index("brush")  # 16 px: named
    kinds[10, :5] = KINDS.index("tube")  # 5 px: too few to name
    kinds[20:, :] = KINDS.index("rack hole 3")
    for seed in range(5):
        got = frame_phrases(kinds, np.random.default_rng(seed))
        assert [k for k, _ in got] == [KINDS.index("rack hole 3"), KINDS.index("brush")]
        assert all(p in PHRASES[KINDS[k]] for k, p in got)
    assert len(frame_phrases(kinds, np.random.default_rng(0), limit=1)) == 1
    # the prompts paired with frames are each task's general wording, never one episode's hole
    assert all("first hole" not in p and "third hole" not in p for p in task_prompts("tube_arrangement_hole"))
    assert "the brush" in corpus() and "brush the tube." in corpus()


def test_regions_pool_the_patch_tokens_by_the_kinds_share_of_each_patch():
    kinds = torch.zeros(1, 32, 32, dtype=torch.uint8)
    kinds[0, :16, :16] = KINDS.index("spoon")  # all of patch 0
    kinds[0, 16:, 16:24] = KINDS.index("spoon")  # half of patch 3
    shares = kind_shares(kinds, 16)
    assert shares.shape == (1, len(KINDS), 4)
    tokens = torch.arange(4.0)[None, :, None].expand(1, 4, 2)  # token p = (p, p)
    region = pool_regions(tokens, shares, torch.tensor([0]), torch.tensor([KINDS.index("spoon")]))
    assert torch.allclose(region, torch.tensor([[1.0, 1.0]]))  # (1 * 0 + 0.5 * 3) / 1.5


def test_the_tokenizer_is_transformers_own_files_within_the_towers_vocabulary(tmp_path):
    from transformers import AutoTokenizer

    from tvfdit.encoders.siglip2 import SIGLIP2_TEXT
    from tvfdit.encoders.tokenizer import HFTokenizer
    from tvfdit.pretrain.text import save_tokenizer

    tok = train_tokenizer(corpus(), 1024, "siglip")
    save_tokenizer(tok, tmp_path)
    loaded = HFTokenizer.from_dir(tmp_path, 16, SIGLIP2_TEXT)
    assert isinstance(AutoTokenizer.from_pretrained(str(tmp_path)), type(tok)) and len(tok) <= 1024
    # a class name transformers 4 knows as well as 5
    assert (
        json.loads((tmp_path / "tokenizer_config.json").read_text())["tokenizer_class"]
        == "PreTrainedTokenizerFast"
    )
    ids = loaded(["The Brush"])["input_ids"][0].tolist()
    assert ids == [*tok("the brush")["input_ids"], *[0] * (16 - len(tok("the brush")["input_ids"]))]
    assert ids[len(tok("the brush")["input_ids"]) - 1] == 1  # EOS appended, pads 0 on the right
    lm = train_tokenizer(corpus(), 1024, "smollm2")
    assert lm("The brush")["input_ids"] == lm("The brush", add_special_tokens=False)["input_ids"]


def _frames(n: int = 6, size: int = 112) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    kinds = np.zeros((n, size, size), np.uint8)
    for i in range(n):
        kinds[i, :40, :40] = KINDS.index("brush")
        kinds[i, 60:, 30:] = KINDS.index("rack hole 2")
    return {"rgb": rng.integers(0, 255, (n, size, size, 3), dtype=np.uint8), "kinds": kinds,
            "task": np.arange(n, dtype=np.uint8) % 2}  # fmt: skip


def test_siglip_pair_saved_loads_through_the_policys_encoders_with_equal_outputs(tmp_path):
    from tvfdit.encoders import HFTokenizer, VisionLanguageEncoders
    from tvfdit.encoders.siglip2 import SIGLIP2_TEXT
    from tvfdit.pretrain.siglip import SiglipPretrainConfig, pretrain_siglip, processor_config, save_siglip

    sig = get_preset("tiny").encoder.siglip2
    tok = train_tokenizer(corpus(), sig.vocab_size, "siglip")
    hf = HFTokenizer(tok, sig.text_length, SIGLIP2_TEXT)
    cfg = SiglipPretrainConfig(steps=2, batch_size=4)
    model, history = pretrain_siglip(
        sig, cfg, _frames(), ("tube_cleaning", "tube_arrangement"), hf, progress=False
    )
    assert len(history) == 2 and np.isfinite(history[-1]["loss"])
    save_siglip(model, tok, tmp_path / "siglip2")
    for name in ("config.json", "model.safetensors", "tokenizer.json", "tokenizer_config.json",
                 "preprocessor_config.json"):  # fmt: skip
        assert (tmp_path / "siglip2" / name).is_file()
    assert json.loads((tmp_path / "siglip2" / "preprocessor_config.json").read_text()) == processor_config(
        112
    )

    policy = (
        get_preset("tiny").with_overrides(['encoder.random_towers=["dinov3"]']).with_weights_dir(tmp_path)
    )
    enc = VisionLanguageEncoders(policy.encoder)
    assert isinstance(enc.siglip2_text.tokenizer, HFTokenizer)
    images = torch.randint(0, 255, (2, 3, 112, 112), dtype=torch.uint8)
    prompts = ["brush the tube.", "The third hole of the rack"]
    with torch.no_grad():
        want_v = model.vision_model(pixel_values=enc.siglip2_vision.transform(images)).last_hidden_state
        want_t = model.text_model(input_ids=hf(prompts)["input_ids"]).last_hidden_state
    assert torch.equal(enc.siglip2_vision(enc.siglip2_vision.transform(images)), want_v)
    assert torch.equal(enc.encode_text(prompts), want_t)


def test_smollm2_tower_saved_loads_through_the_policys_encoders_with_equal_outputs(tmp_path):
    from tvfdit.encoders import HFTokenizer, VisionLanguageEncoders
    from tvfdit.pretrain.language import (
        LanguagePretrainConfig,
        build_language_model,
        heldout_loss,
        pretrain_language,
        save_language_model,
    )

    lm = get_preset("dinov3-smollm2-tiny").encoder.smollm2
    texts = corpus()
    tok = train_tokenizer(texts, lm.vocab_size, "smollm2")
    model, _ = pretrain_language(
        lm, LanguagePretrainConfig(steps=20, batch_size=8), texts, tok, progress=False
    )
    assert (
        heldout_loss(model, tok, texts, 48)
        < heldout_loss(build_language_model(lm, tok, 0), tok, texts, 48) - 1
    )
    save_language_model(model, tok, tmp_path / "smollm2")
    policy = (
        get_preset("dinov3-smollm2-tiny")
        .with_overrides(['encoder.random_towers=["dinov3"]'])
        .with_weights_dir(tmp_path)
    )
    enc = VisionLanguageEncoders(policy.encoder)
    assert isinstance(enc.smollm2.tokenizer, HFTokenizer)
    prompts = ["brush the tube.", "set the tube in the designated hole."]
    batch = enc.smollm2.tokenizer(prompts)
    with torch.no_grad():
        want = model.model(
            input_ids=batch["input_ids"], attention_mask=batch["attention_mask"]
        ).last_hidden_state
    assert batch["input_ids"][0, 0].item() == tok("brush", add_special_tokens=False)["input_ids"][0]
    assert torch.equal(enc.encode_text(prompts), want)


def test_one_run_fills_one_folder_with_every_tower_and_demo_needs_no_random_towers(tmp_path):
    from tvfdit.demo import DemoConfig, demo_policy_config
    from tvfdit.encoders import VisionLanguageEncoders
    from tvfdit.pretrain.language import LanguagePretrainConfig
    from tvfdit.pretrain.run import STAGE_TOWERS, PretrainConfig, run_pretrain
    from tvfdit.pretrain.siglip import SiglipPretrainConfig
    from tvfdit.pretrain.vision import VisionPretrainConfig

    cfg = PretrainConfig(
        frames=12, heldout_scenes=1, poses=2, tasks=("transfer_cube", "tube_cleaning"), towers=STAGE_TOWERS,
        vision=VisionPretrainConfig(steps=2, batch_size=4), siglip=SiglipPretrainConfig(steps=2, batch_size=4),
        language=LanguagePretrainConfig(steps=2, batch_size=4), smolvlm=VisionPretrainConfig(steps=2, batch_size=4),
    )  # fmt: skip
    folder = run_pretrain(cfg, tmp_path / "w", tmp_path / "frames", command="test", progress=False)
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["towers"] == ["dinov3", "siglip2", "smollm2", "smolvlm2"]
    sig, lm = manifest["stages"]["siglip2"], manifest["stages"]["smollm2"]
    assert sig["config_hash"] == cfg.stage_hash("siglip2") and sig["command"] == "test"
    assert {"random", "pretrained"} <= set(sig["probe"]) and "objects" in sig["probe"]["pretrained"]
    assert lm["probe"]["random"]["heldout_nats"] > lm["probe"]["pretrained"]["heldout_nats"] - 10
    assert {"train", "probe", "total"} <= set(sig["wall_seconds"]) and lm["wall_seconds"]["total"] > 0

    vlm = manifest["stages"]["smolvlm2"]
    assert vlm["pretrained_parts"] == ["model.vision_model"] and "random" in vlm["note"]
    assert set(vlm["probe"]) == {"random", "pretrained"}
    for preset in ("tiny", "tiny-demo", "dinov3-smollm2-tiny", "smolvlm2-tiny"):
        policy = demo_policy_config(DemoConfig(preset=preset, weights="sim"), folder)
        assert policy.encoder.random_towers == () and policy.encoder.weights == "pretrained"
    VisionLanguageEncoders(demo_policy_config(DemoConfig(preset="tiny", weights="sim"), folder).encoder)

    # resumable per tower: a rerun trains nothing; another SigLIP2 config retrains that tower alone
    stamp = {t: (folder / t / "config.json").stat().st_mtime_ns for t in STAGE_TOWERS}
    run_pretrain(cfg, folder, tmp_path / "frames", progress=False)
    assert {t: (folder / t / "config.json").stat().st_mtime_ns for t in STAGE_TOWERS} == stamp
    other = PretrainConfig(**{**cfg.__dict__, "siglip": SiglipPretrainConfig(steps=3, batch_size=4)})
    assert other.hash() == cfg.hash() and other.stage_hash("siglip2") != cfg.stage_hash("siglip2")
    run_pretrain(other, folder, tmp_path / "frames", progress=False)
    after = {t: (folder / t / "config.json").stat().st_mtime_ns for t in STAGE_TOWERS}
    assert after["dinov3"] == stamp["dinov3"] and after["smollm2"] == stamp["smollm2"]
    assert after["siglip2"] != stamp["siglip2"]
    assert (
        json.loads((folder / "manifest.json").read_text())["stages"]["siglip2"]["config"]["training"]["steps"]
        == 3
    )


def test_a_preset_builds_its_own_towers_by_default():
    from tvfdit.config import ConfigError
    from tvfdit.pretrain.run import PretrainConfig

    assert PretrainConfig(preset="tiny").stages == ("siglip2",)
    assert PretrainConfig(preset="dinov3-smollm2-tiny").stages == ("smollm2",)
    assert PretrainConfig(preset="smolvlm2-tiny").stages == ("smolvlm2",)
    assert PretrainConfig(preset="smolvlm2-tiny").hash() == PretrainConfig(preset="tiny").hash()  # one folder
    assert PretrainConfig(preset="tiny").tower("smollm2") == get_preset("dinov3-smollm2-tiny").encoder.smollm2
    assert PretrainConfig(image_size=64).tower("siglip2").image_size == 64
    with pytest.raises(ConfigError, match="towers"):
        PretrainConfig(towers=("dinov3", "clip"))


def test_smolvlm2_whole_model_with_the_pretrained_vision_tower_loads_through_the_policys_encoders(tmp_path):
    from tvfdit.encoders import HFTokenizer, VisionLanguageEncoders
    from tvfdit.encoders.smolvlm2 import IMAGE_TOKEN
    from tvfdit.pretrain.smolvlm import (
        build_smolvlm,
        pretrain_smolvlm_vision,
        save_smolvlm,
        tile_frames,
        vision_of,
    )
    from tvfdit.pretrain.vision import VisionPretrainConfig

    vlm = get_preset("smolvlm2-tiny").encoder.smolvlm2
    frames = {**_frames(4), "depth": np.full((4, 112, 112), 800, np.uint16)}
    tiles = tile_frames(vlm, frames)
    # the tiles are the transform's own pixels, before its normalisation
    rgb = torch.from_numpy(frames["rgb"]).permute(0, 3, 1, 2)
    tf = VisionLanguageEncoders(get_preset("smolvlm2-tiny").encoder).smolvlm2.transform
    assert tiles["rgb"].shape == (4, 192, 192, 3) and tiles["kinds"].shape == (4, 192, 192)
    assert torch.allclose(
        torch.from_numpy(tiles["rgb"]).permute(0, 3, 1, 2).float() / 127.5 - 1, tf(rgb), atol=1e-5
    )
    model, tok, _ = pretrain_smolvlm_vision(vlm, VisionPretrainConfig(steps=2, batch_size=2), tiles,
                                                  corpus(), progress=False)  # fmt: skip
    start, _ = build_smolvlm(vlm, 0, corpus())
    trained, initial = model.state_dict(), start.state_dict()
    changed = {k for k in trained if not torch.equal(trained[k], initial[k])}
    assert changed and all(
        k.startswith("model.vision_model.") for k in changed
    )  # only the vision tower trained
    save_smolvlm(model, tok, tmp_path / "smolvlm2")
    assert int(model.config.image_token_id) == tok.convert_tokens_to_ids(IMAGE_TOKEN) < vlm.vocab_size

    enc = VisionLanguageEncoders(get_preset("smolvlm2-tiny").with_weights_dir(tmp_path).encoder)
    assert isinstance(enc.smolvlm2.tokenizer, HFTokenizer)
    loaded = enc.smolvlm2.model.state_dict()
    assert set(loaded) == set(trained) and all(torch.equal(loaded[k], trained[k]) for k in trained)
    images = torch.randint(0, 255, (1, 3, 3, 112, 112), dtype=torch.uint8)
    pixels = enc.smolvlm2.transform(images.flatten(0, 1))
    with torch.no_grad():
        want = vision_of(model)(pixel_values=pixels).last_hidden_state
    assert torch.equal(vision_of(enc.smolvlm2.model)(pixel_values=pixels).last_hidden_state, want)
    assert enc.encode_joint(images, ["brush the tube."]).shape[:2] == (1, 3 * (9 + 3) + vlm.text_length)
