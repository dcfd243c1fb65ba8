import dataclasses
import os

import numpy as np
import pytest
import torch

from helpers import make_observation, unit_stats
from tvfdit.config import EncoderConfig, SmolLM2Config, SmolVLM2Config, get_preset
from tvfdit.models import ObservationError, TVFDiTPolicy
from tvfdit.normalize import MissingStatisticError


def test_tiny_shapes_through_every_module(tiny_policy, tiny_cfg):
    obs = make_observation(tiny_cfg, batch=2)
    vision = tiny_policy.encode_images(obs["images"])
    assert vision.shape == (2, 3, 3, 49, 320)  # (B, T, C, P, Dv)
    text = tiny_policy.encode_prompts(obs["prompt"])
    assert text.shape == (2, 16, 128)  # (B, L, Dt)
    cond = tiny_policy.condition(obs)
    assert cond.shape == (2, 16, 128)  # (B, L, D)
    actions = tiny_policy.sample_actions(obs, generator=torch.Generator().manual_seed(0))
    assert actions.shape == (2, 32, 14) and actions.dtype == torch.float32
    batch = dict(obs, actions=torch.rand(2, 32, 14), action_pad=torch.zeros(2, 32, dtype=torch.bool))
    loss, metrics = tiny_policy.compute_loss(batch, generator=torch.Generator().manual_seed(0))
    assert loss.ndim == 0 and loss.dtype == torch.float32 and metrics["loss"] == pytest.approx(loss.item())


@pytest.mark.slow
def test_paper_shapes():
    cfg = get_preset("paper")
    torch.manual_seed(0)
    policy = TVFDiTPolicy(cfg).eval()
    policy.set_normalization(unit_stats(14))
    obs = make_observation(cfg, batch=1)
    vision = policy.encode_images(obs["images"])
    assert vision.shape == (1, 3, 3, 196, 384 + 768)
    assert policy.encode_prompts(obs["prompt"]).shape == (1, 64, 768)
    cond = policy.condition(obs)
    assert cond.shape == (1, 64, 512)
    assert policy.sample_actions(obs, num_steps=2).shape == (1, 32, 14)


def _small_baseline(encoder: EncoderConfig):
    tiny = get_preset("tiny")
    return tiny.replace(name="baseline", encoder=encoder)


def test_smolvlm2_baseline_shapes():
    vlm = SmolVLM2Config(
        image_size=64, patch_size=16, scale_factor=2, vision_width=64, vision_layers=1, vision_heads=2,
        vision_ffn=128, text_width=64, text_layers=1, text_heads=2, text_kv_heads=1, text_ffn=128,
        vocab_size=1024, image_token_id=1000, text_length=8,
    )  # fmt: skip
    cfg = _small_baseline(EncoderConfig(dinov3=None, siglip2=None, smolvlm2=vlm))
    torch.manual_seed(0)
    policy = TVFDiTPolicy(cfg).eval()
    policy.set_normalization(unit_stats(14))
    obs = make_observation(cfg, batch=2)
    cond = policy.condition(obs)
    # 9 images x (4 image tokens + 3 markers) + 8 text tokens
    assert cond.shape == (2, 9 * 7 + 8, 128)
    assert policy.sample_actions(obs).shape == (2, 32, 14)
    assert policy.adapter is None


def test_dinov3_smollm2_baseline_shapes():
    lm = SmolLM2Config(width=64, layers=1, heads=2, kv_heads=1, ffn=128, vocab_size=1024, text_length=8)
    tiny = get_preset("tiny")
    cfg = _small_baseline(EncoderConfig(dinov3=tiny.encoder.dinov3, siglip2=None, smollm2=lm))
    policy = TVFDiTPolicy(cfg).eval()
    policy.set_normalization(unit_stats(14))
    obs = make_observation(cfg, batch=2)
    assert policy.encode_images(obs["images"]).shape == (2, 3, 3, 49, 192)  # DINOv3 tokens alone
    assert policy.encode_prompts(obs["prompt"]).shape == (2, 8, 64)
    assert policy.sample_actions(obs).shape == (2, 32, 14)


def test_state_token_is_appended():
    cfg = get_preset("tiny").replace(state_dim=14)
    policy = TVFDiTPolicy(cfg).eval()
    policy.set_normalization(unit_stats(14), unit_stats(14))
    obs = make_observation(cfg, batch=2)
    assert policy.condition(obs).shape == (2, 17, 128)
    del obs["state"]
    with pytest.raises(ObservationError, match="state"):
        policy.condition(obs)


def test_state_is_normalised_with_its_own_statistics(tmp_path):
    cfg = get_preset("tiny").replace(state_dim=2, norm_margin=0.0)
    policy = TVFDiTPolicy(cfg).eval()
    policy.set_normalization(unit_stats(14))
    state = torch.tensor([[0.5, 10.0]])
    with pytest.raises(MissingStatisticError, match="state normalisation statistics"):
        policy.state_token(state, torch.float32)
    policy.set_normalization(unit_stats(14), {"min": np.array([0.0, 0.0]), "max": np.array([1.0, 20.0])})
    # [0.5, 10] is the middle of [0, 1] x [0, 20]: normalised to (0, 0) up to the 1e-6 margin
    w, b = policy.state_proj.weight, policy.state_proj.bias
    want = (torch.tensor([[0.0, 0.0]]) @ w.T + b).unsqueeze(1)
    torch.testing.assert_close(policy.state_token(state, torch.float32), want, atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="state_dim=2"):
        policy.set_normalization(unit_stats(14), unit_stats(3))
    policy.save_pretrained(tmp_path / "p")
    loaded = TVFDiTPolicy.from_pretrained(tmp_path / "p")
    torch.testing.assert_close(loaded.state_token(state, torch.float32), want, atol=1e-5, rtol=0)
    assert loaded.state_stats["max"] == [1.0, 20.0]


def test_tiny_overfits_one_batch():
    """Loss falls > 10x and sampling reproduces each sample's own actions."""
    cfg = get_preset("tiny")
    torch.manual_seed(0)
    policy = TVFDiTPolicy(cfg)
    b = 4
    images = torch.zeros(b, cfg.n_frames, 3, 112, 112, dtype=torch.uint8)
    for i in range(b):  # a coloured square at a different place in each scene
        y, x = 10 + 20 * i, 70 - 15 * i
        images[i, :, i % 3, y : y + 24, x : x + 24] = 255
    obs = {
        "images": {cam: images.roll(8 * c, dims=-1) for c, cam in enumerate(cfg.cameras)},
        "prompt": ["transfer the cube", "insert the peg", "pick up the tube", "scrub with the brush"],
    }
    t = torch.linspace(0, 1, cfg.chunk_size)[None, :, None]
    phase = torch.arange(b)[:, None, None] + torch.arange(cfg.action_dim)[None, None, :] * 0.3
    actions = 0.8 * torch.sin(2.0 * t * torch.pi + phase)  # smooth, different per sample
    policy.set_normalization({"min": -np.ones(14), "max": np.ones(14)})
    feats = {
        "vision_features": policy.encode_images(obs["images"]),
        "text_features": policy.encode_prompts(obs["prompt"]),
    }
    batch = {**feats, "actions": actions, "action_pad": torch.zeros(b, cfg.chunk_size, dtype=torch.bool)}
    opt = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=1e-3, weight_decay=0.0)
    gen = torch.Generator().manual_seed(0)
    policy.train()
    losses = []
    for _ in range(400):
        loss, _ = policy.compute_loss(batch, generator=gen)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    first, last = np.mean(losses[:10]), np.mean(losses[-20:])
    assert last < first / 10, (first, last)
    policy.eval()
    sampled = policy.sample_actions(feats, generator=torch.Generator().manual_seed(1))
    err = (sampled - actions).abs()
    assert err.mean() < 0.15, err.mean()
    # each sample matches its own actions better than any other sample's
    dist = torch.cdist(sampled.flatten(1), actions.flatten(1))
    assert torch.equal(dist.argmin(1), torch.arange(b))


def test_sampling_is_deterministic_for_a_generator(tiny_policy, tiny_cfg):
    obs = make_observation(tiny_cfg)
    a1 = tiny_policy.sample_actions(obs, generator=torch.Generator().manual_seed(5))
    a2 = tiny_policy.sample_actions(obs, generator=torch.Generator().manual_seed(5))
    a3 = tiny_policy.sample_actions(obs, generator=torch.Generator().manual_seed(6))
    assert torch.equal(a1, a2) and not torch.equal(a1, a3)


def test_save_load_gives_identical_actions(tiny_policy, tiny_cfg, tmp_path):
    with torch.no_grad():  # make the expert non-trivial
        for p in tiny_policy.expert.parameters():
            p.add_(0.02 * torch.randn_like(p))
    obs = make_observation(tiny_cfg)
    before = tiny_policy.sample_actions(obs, generator=torch.Generator().manual_seed(3))
    path = tiny_policy.save_pretrained(tmp_path / "ckpt")
    assert {"config.json", "model.safetensors", "normalization.json"} <= {p.name for p in path.iterdir()}
    loaded = TVFDiTPolicy.from_pretrained(path)
    after = loaded.sample_actions(obs, generator=torch.Generator().manual_seed(3))
    assert torch.equal(before, after)
    assert loaded.config == tiny_cfg and loaded.stats == tiny_policy.stats
    assert loaded.recorded_with == {}  # nothing recorded: nothing written


def test_recording_settings_travel_with_the_checkpoint(tiny_policy, tmp_path):
    from tvfdit.eval.evaluate import recorded_scene

    assert recorded_scene(tiny_policy.save_pretrained(tmp_path / "plain"))["fovy"] == ()
    tiny_policy.recorded_with = {"task": "transfer_cube", "fovy": [["top", 45.0]]}
    try:
        path = tiny_policy.save_pretrained(tmp_path / "ckpt")
    finally:
        tiny_policy.recorded_with = {}
    assert TVFDiTPolicy.from_pretrained(path).recorded_with == {
        "task": "transfer_cube",
        "fovy": [["top", 45.0]],
    }
    assert recorded_scene(path)["fovy"] == (("top", 45.0),)


def test_training_prompts_travel_with_the_checkpoint_and_are_evals_default(tiny_policy, tmp_path):
    from tvfdit.eval.evaluate import default_prompt
    from tvfdit.sim import prompt_variants

    concise = prompt_variants("transfer_cube")["concise"]
    plain = tiny_policy.save_pretrained(tmp_path / "plain")
    assert TVFDiTPolicy.from_pretrained(plain).trained_prompts == []
    assert default_prompt(plain, "transfer_cube") == concise  # nothing known: the task's concise prompt
    detailed = prompt_variants("transfer_cube")["detailed"]
    multi_task = [detailed, prompt_variants("insertion")["detailed"]]  # a policy of two tasks
    cases = (
        (["hand the red cube over"], "hand the red cube over"),
        (["a", "b"], concise),
        (multi_task, detailed),
    )
    for prompts, want in cases:
        tiny_policy.trained_prompts = prompts
        try:
            path = tiny_policy.save_pretrained(tmp_path / "ckpt")
        finally:
            tiny_policy.trained_prompts = []
        assert TVFDiTPolicy.from_pretrained(path).trained_prompts == prompts
        # several prompts: the one that is this task's, else none is the default
        assert default_prompt(path, "transfer_cube") == want


def test_weights_in_one_training_buffer_save_and_load(tiny_cfg, tmp_path):
    from tvfdit.train.flat import FlatParameters

    torch.manual_seed(0)
    policy = TVFDiTPolicy(tiny_cfg)
    policy.set_normalization(unit_stats(tiny_cfg.action_dim))
    flat = FlatParameters([p for p in policy.parameters() if p.requires_grad])  # as the trainer does
    with torch.no_grad():
        flat.data.add_(0.01 * torch.randn_like(flat.data))
    loaded = TVFDiTPolicy.from_pretrained(policy.save_pretrained(tmp_path / "ckpt"))
    want = dict(policy.state_dict())
    got = loaded.state_dict()
    assert want.keys() == got.keys() and all(torch.equal(want[k], got[k]) for k in want)


def test_tied_weights_are_stored_once_and_restored(tmp_path):
    from safetensors.torch import load_file, load_model, save_file

    from tvfdit.models.pretrained import _untied

    def tied() -> torch.nn.Module:
        m = torch.nn.Sequential(torch.nn.Embedding(5, 3), torch.nn.Linear(3, 5, bias=False))
        m[1].weight = m[0].weight
        return m

    src = tied()
    tensors, names = _untied(src.state_dict())
    assert sorted(tensors) == ["0.weight"] and names == {"1.weight": "0.weight"}
    save_file(tensors, str(tmp_path / "m.safetensors"), metadata=names)
    dst = tied()
    missing, unexpected = load_model(dst, str(tmp_path / "m.safetensors"), strict=False)
    assert not missing and not unexpected
    assert torch.equal(dst[1].weight, src[0].weight) and dst[1].weight is dst[0].weight
    assert list(load_file(str(tmp_path / "m.safetensors"))) == ["0.weight"]


def test_save_replaces_previous_checkpoint_atomically(tiny_policy, tmp_path, monkeypatch):
    path = tiny_policy.save_pretrained(tmp_path / "ckpt")
    good = (path / "model.safetensors").read_bytes()

    def crash(*args, **kwargs):
        raise OSError("disk full")

    import safetensors.torch

    monkeypatch.setattr(safetensors.torch, "save_file", crash)
    with pytest.raises(OSError, match="disk full"):
        tiny_policy.save_pretrained(path)
    assert (path / "model.safetensors").read_bytes() == good
    assert [p.name for p in tmp_path.iterdir()] == ["ckpt"]  # no temporary left behind
    TVFDiTPolicy.from_pretrained(path)


def test_missing_statistics_is_an_error(tiny_cfg):
    policy = TVFDiTPolicy(tiny_cfg)
    with pytest.raises(MissingStatisticError, match="set_normalization"):
        policy.sample_actions(make_observation(tiny_cfg))


@pytest.mark.parametrize(
    "mutate,match",
    [
        (lambda o: o["images"].pop("left_wrist"), "missing camera"),
        (lambda o: o["images"].update(top=o["images"]["top"][:, :2]), "n_frames=3"),
        (
            lambda o: o["images"].update(top=torch.zeros(2, 3, 3, 96, 96, dtype=torch.uint8)),
            "image_size=\\(112, 112\\)",
        ),
        (lambda o: o["images"].update(top=o["images"]["top"].permute(0, 1, 3, 4, 2)), "channels-last"),
        (lambda o: o["images"].update(top=o["images"]["top"].float()), "uint8"),
        (lambda o: o.update(prompt=["only one"]), "1 prompts for a batch of 2"),
    ],
)
def test_bad_observations_are_named(tiny_policy, tiny_cfg, mutate, match):
    obs = make_observation(tiny_cfg)
    mutate(obs)
    with pytest.raises(ObservationError, match=match):
        tiny_policy.sample_actions(obs)


def test_nan_actions_are_rejected(tiny_policy, tiny_cfg):
    obs = make_observation(tiny_cfg)
    actions = torch.zeros(2, 32, 14)
    actions[1, 5, 3] = float("nan")
    with pytest.raises(ObservationError, match=r"NaN.*\[1, 5, 3\]"):
        tiny_policy.compute_loss(dict(obs, actions=actions))
    feats = {
        "vision_features": torch.full((2, 3, 3, 49, 320), float("nan")),
        "text_features": torch.zeros(2, 16, 128),
    }
    with pytest.raises(ObservationError, match="vision_features contains NaN"):
        tiny_policy.sample_actions(feats)


def test_wrong_feature_shape_is_named(tiny_policy):
    feats = {"vision_features": torch.zeros(2, 3, 2, 49, 320), "text_features": torch.zeros(2, 16, 128)}
    with pytest.raises(ObservationError, match="feature cache"):
        tiny_policy.sample_actions(feats)


def test_encoders_receive_no_gradient(tiny_cfg):
    policy = TVFDiTPolicy(tiny_cfg)
    policy.set_normalization(unit_stats(14))
    policy.train()
    obs = make_observation(tiny_cfg)
    loss, _ = policy.compute_loss(dict(obs, actions=torch.rand(2, 32, 14)))
    loss.backward()
    assert all(p.grad is None for p in policy.encoders.parameters())
    assert policy.adapter.img_proj.weight.grad is not None
    assert not policy.encoders.training
    assert dataclasses.replace(tiny_cfg) == policy.config


def test_a_save_sweeps_the_partial_folders_of_killed_saves(tiny_policy, tmp_path):
    dead = 2**22 + 1  # above any Linux pid_max: no such process
    killed = tmp_path / f".ckpt.partial-{dead}-0123abcd"
    (killed / "encoders").mkdir(parents=True)
    live = tmp_path / f".ckpt.partial-{os.getpid()}-4567cdef"  # this process, saving it now
    live.mkdir()
    tiny_policy.save_pretrained(tmp_path / "ckpt")
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["ckpt", live.name])
