import pytest
import torch

from helpers import make_observation
from tvfdit.config import ReadoutConfig
from tvfdit.models import ObservationError, TVFDiTPolicy
from tvfdit.models.inference import PLAIN, InferenceEngine, InferenceOptions


def _perturbed(policy):
    with torch.no_grad():  # a trained-looking expert, so that the condition matters
        for p in policy.expert.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return policy


def _fresh_policy(cfg):
    """A policy of ``cfg`` built as the ``tiny_policy`` fixture builds its own."""
    from helpers import unit_stats

    torch.manual_seed(0)
    policy = TVFDiTPolicy(cfg)
    policy.set_normalization(unit_stats(cfg.action_dim))
    return policy.eval()


def _readout_policy(cfg):
    policy = _fresh_policy(cfg)
    with torch.no_grad():  # read-out tokens large enough to move the actions
        for p in policy.conditioner.readout.parameters():
            p.normal_(0.0, 0.05)
    return policy


def _stream(cfg, n_steps):
    """Observations of consecutive control steps: frame k enters, frame k-3 leaves."""
    frames = make_observation(cfg, batch=1, seed=0)["images"]
    seq = {cam: torch.cat([frames[cam][0]] * 3 + [make_observation(cfg, 1, seed=s)["images"][cam][0] for s in range(1, n_steps + 3)]) for cam in cfg.cameras}  # fmt: skip
    for k in range(n_steps):
        ids = [k, k + 1, k + 2]
        obs = {"images": {cam: seq[cam][ids][None] for cam in cfg.cameras}, "prompt": "transfer the cube"}
        yield obs, ids


@pytest.mark.parametrize("variant", ["preset", "readout", "action_patch"])
def test_optimised_path_equals_plain_path(tiny_cfg, tiny_policy, variant):
    import dataclasses

    if (
        variant == "readout"
    ):  # the adapter's read-out tokens: kept per frame by the engine like its keys/values
        tiny_cfg = tiny_cfg.replace(readout=ReadoutConfig(tokens=2))
        tiny_policy = _readout_policy(tiny_cfg)
    elif variant == "action_patch":  # 4 actions per expert token: 8 tokens for the 32-action chunk
        tiny_cfg = tiny_cfg.replace(expert=dataclasses.replace(tiny_cfg.expert, action_patch=4))
        tiny_policy = _fresh_policy(tiny_cfg)
        assert tiny_policy.expert.pos_emb.shape[0] == tiny_cfg.chunk_size // 4
    policy = _perturbed(tiny_policy)
    plain = InferenceEngine(policy, PLAIN)
    plain_out = [
        plain.sample_actions(o, torch.Generator().manual_seed(k))
        for k, (o, _) in enumerate(_stream(tiny_cfg, 4))
    ]
    fast = InferenceEngine(policy, InferenceOptions(dtype="fp32"))
    for k, (obs, ids) in enumerate(_stream(tiny_cfg, 4)):
        out = fast.sample_actions(obs, torch.Generator().manual_seed(k), frame_ids=ids)
        assert torch.allclose(out, plain_out[k], atol=1e-4), (k, (out - plain_out[k]).abs().max())
    # 9 images the first step, then only the 3 new ones (one frame per camera) per step
    assert fast.frames_encoded == 9 + 3 * 3
    assert plain.frames_encoded == 9 * 4
    assert set(fast.last_timings) == {"encoders", "adapter", "denoise", "total"}
    # and the policy's own sample_actions agrees too
    obs, _ = next(_stream(tiny_cfg, 1))
    assert torch.allclose(
        policy.sample_actions(obs, torch.Generator().manual_seed(0)), plain_out[0], atol=1e-4
    )


@pytest.mark.filterwarnings("ignore:dtype=bf16 on a CPU without")  # numerics, not speed
def test_bf16_path_is_close(tiny_cfg, tiny_policy):
    policy = _perturbed(tiny_policy)
    obs, ids = next(_stream(tiny_cfg, 1))
    ref = policy.sample_actions(obs, torch.Generator().manual_seed(0))
    fast = InferenceEngine(policy, InferenceOptions(dtype="bf16"))
    out = fast.sample_actions(obs, torch.Generator().manual_seed(0), frame_ids=ids)
    assert out.dtype == torch.float32 and policy.expert.action_in.weight.dtype == torch.bfloat16
    assert policy.action_low.dtype == torch.float32  # normalisation stays fp32
    assert (out - ref).abs().mean() < 0.05
    # SigLIP2's tanh-approximate GELU became the exact one (the CPU's bf16 kernel for it is slow)
    from transformers.activations import GELUTanh

    acts = [getattr(m, "activation_fn", None) for m in policy.encoders.modules()]
    assert sum(a is not None for a in acts) > 0 and not any(isinstance(a, GELUTanh) for a in acts)


def test_bf16_on_a_cpu_without_bf16_units_warns(tiny_cfg, monkeypatch):
    import tvfdit.models.inference as inference

    torch.manual_seed(0)
    monkeypatch.setattr(inference, "cpu_has_bf16_matmul", lambda: False)
    with pytest.warns(UserWarning, match="without bf16 matrix units"):
        InferenceEngine(TVFDiTPolicy(tiny_cfg), InferenceOptions(dtype="bf16"))


def test_fp32_path_keeps_the_tanh_gelu(tiny_cfg):
    from transformers.activations import GELUTanh

    torch.manual_seed(0)
    policy = TVFDiTPolicy(tiny_cfg)
    InferenceEngine(policy, InferenceOptions(dtype="fp32"))
    assert any(isinstance(getattr(m, "activation_fn", None), GELUTanh) for m in policy.encoders.modules())


def test_column_major_weights_keep_values_and_shapes(tiny_policy):
    policy = tiny_policy
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    engine = InferenceEngine(policy, InferenceOptions(dtype="fp32"))
    linears = [m for part in engine._dense_parts() for m in part.modules() if isinstance(m, torch.nn.Linear)]
    assert engine.column_major_weights == len(linears) > 10
    assert all(m.weight.t().is_contiguous() and not m.weight.is_contiguous() for m in linears)
    after = policy.state_dict()
    assert after.keys() == before.keys()
    assert all(after[k].shape == v.shape and torch.equal(after[k], v) for k, v in before.items())
    text = [m for m in policy.encoders.siglip2_text.modules() if isinstance(m, torch.nn.Linear)]
    assert text and all(m.weight.is_contiguous() for m in text)  # prompts are encoded once: left as is
    fc1, key = policy.expert.blocks[0].mlp.fc1, "expert.blocks.0.mlp.fc1"
    x = torch.randn(32, fc1.in_features)
    assert torch.allclose(fc1(x), x @ before[f"{key}.weight"].t() + before[f"{key}.bias"], atol=1e-5)


@pytest.mark.filterwarnings("ignore:dtype=bf16 on a CPU without")  # numerics, not speed
@pytest.mark.parametrize(
    "options", [InferenceOptions(dtype="fp32", column_major=False), InferenceOptions(dtype="bf16")]
)
def test_column_major_only_for_cpu_fp32(tiny_cfg, options):
    torch.manual_seed(0)
    policy = TVFDiTPolicy(tiny_cfg)
    engine = InferenceEngine(policy, options)
    assert engine.column_major_weights == 0
    assert policy.expert.blocks[0].mlp.fc1.weight.is_contiguous()


def test_frame_ids_need_batch_one(tiny_cfg, tiny_policy):
    engine = InferenceEngine(tiny_policy, InferenceOptions(dtype="fp32"))
    with pytest.raises(ObservationError, match="frame_ids"):
        engine.sample_actions(make_observation(tiny_cfg, batch=2), frame_ids=[0, 1, 2])


def test_prompt_features_are_computed_once(tiny_cfg, tiny_policy, monkeypatch):
    calls = []
    real = tiny_policy.encoders.encode_text
    monkeypatch.setattr(tiny_policy.encoders, "encode_text", lambda p: calls.append(list(p)) or real(p))
    a = tiny_policy.encode_prompts(["a", "b", "a"])
    b = tiny_policy.encode_prompts(["b", "a"])
    assert calls == [["a", "b"]]
    assert torch.equal(a[0], b[1]) and torch.equal(a[1], b[0])


def test_prompt_cache_keeps_the_most_recently_used_within_its_bound(tiny_policy, monkeypatch):
    calls = []
    real = tiny_policy.encoders.encode_text
    monkeypatch.setattr(tiny_policy.encoders, "encode_text", lambda p: calls.append(list(p)) or real(p))
    tiny_policy.prompts.cache_size = 2
    first = tiny_policy.encode_prompts(["a"])
    tiny_policy.encode_prompts(["b"])
    tiny_policy.encode_prompts(["a"])  # a is now the most recently used
    tiny_policy.encode_prompts(["c"])  # evicts b, not a
    assert [key[0] for key in tiny_policy.prompts._cache] == ["a", "c"]
    for i in range(10):  # a server fed ever new prompts keeps only the bound
        tiny_policy.encode_prompts([f"prompt {i}"])
    assert len(tiny_policy.prompts._cache) == 2
    assert torch.equal(tiny_policy.encode_prompts(["a", "x", "y", "a"])[0], first[0])  # more than the bound
    assert calls[:4] == [["a"], ["b"], ["c"], ["prompt 0"]]


def test_deployment_checkpoint_without_text_tower(tiny_cfg, tiny_policy, tmp_path):
    policy = _perturbed(tiny_policy)
    prompts = ["transfer the cube", "insert the peg"]
    obs = make_observation(tiny_cfg, batch=2)
    obs["prompt"] = prompts
    ref = policy.sample_actions(obs, torch.Generator().manual_seed(0))
    path = policy.save_pretrained(tmp_path / "deploy", deploy_prompts=prompts)
    full = policy.save_pretrained(tmp_path / "full")
    assert (path / "model.safetensors").stat().st_size < (full / "model.safetensors").stat().st_size
    deployed = TVFDiTPolicy.from_pretrained(path)
    assert deployed.encoders.text_tower is None
    n_text = sum(p.numel() for p in policy.encoders.siglip2_text.parameters())
    n_all = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    assert n_all(deployed) == n_all(policy) - n_text
    assert torch.equal(deployed.sample_actions(obs, torch.Generator().manual_seed(0)), ref)
    obs["prompt"] = ["scrub the tube", "insert the peg"]
    with pytest.raises(ObservationError, match=r"'scrub the tube'.*unknown to this deployment checkpoint"):
        deployed.sample_actions(obs)


def test_compiled_cpu_engine_compiles_with_inductor_freezing(tiny_policy):
    """Inductor reads ``freezing`` from its config when a graph compiles (at the first calls), not from
    ``torch.compile(options=...)``: the engine turns it on around its own calls only."""
    import torch._inductor.config as inductor_config

    engine = InferenceEngine(tiny_policy, InferenceOptions(dtype="fp32", compile=True))
    assert not inductor_config.freezing
    with engine._compile_context():
        assert inductor_config.freezing
    assert not inductor_config.freezing
    with InferenceEngine(tiny_policy, InferenceOptions(dtype="fp32"))._compile_context():
        assert not inductor_config.freezing  # eager: nothing to freeze


@pytest.mark.slow
def test_compiled_path_equals_plain_path(tiny_cfg):
    """torch.compile of towers, adapter and expert (inductor freezing on the CPU) changes no action."""
    from helpers import shallow, unit_stats

    cfg = shallow(tiny_cfg)
    assert cfg.expert.cross_blocks == (0,) and dict(cfg.encoder.dinov3.model_kwargs)["depth"] == 1
    torch.manual_seed(0)
    policy = _perturbed(TVFDiTPolicy(cfg))
    policy.set_normalization(unit_stats(cfg.action_dim))
    plain = InferenceEngine(policy, PLAIN)
    want = [
        plain.sample_actions(o, torch.Generator().manual_seed(k)) for k, (o, _) in enumerate(_stream(cfg, 2))
    ]
    fast = InferenceEngine(policy, InferenceOptions(dtype="fp32", compile=True))
    for k, (obs, ids) in enumerate(_stream(cfg, 2)):  # 9 new frames, then 3: two compiled shapes
        out = fast.sample_actions(obs, torch.Generator().manual_seed(k), frame_ids=ids)
        assert torch.allclose(out, want[k], atol=1e-4), (k, (out - want[k]).abs().max())
    assert "_orig_mod" not in "".join(policy.state_dict())  # compiled in place: checkpoint keys unchanged


def test_a_control_step_projects_only_its_new_frames(tiny_cfg, tiny_policy, monkeypatch):
    """The adapter's keys/values of frames still in the history are reused, not recomputed."""
    projected = []
    real = tiny_policy.adapter.frame_kv
    monkeypatch.setattr(
        tiny_policy.adapter, "frame_kv", lambda x, cams: projected.append(list(cams)) or real(x, cams)
    )
    engine = InferenceEngine(tiny_policy, InferenceOptions(dtype="fp32"))
    for k, (obs, ids) in enumerate(_stream(tiny_cfg, 3)):
        engine.sample_actions(obs, torch.Generator().manual_seed(k), frame_ids=ids)
    assert projected == [[0, 1, 2] * 3, [0, 1, 2], [0, 1, 2]]
    assert len(engine.history.frames) == 9  # frames that left the history are forgotten
    engine.reset()
    obs, ids = next(_stream(tiny_cfg, 1))
    engine.sample_actions(obs, torch.Generator().manual_seed(0), frame_ids=ids)
    assert projected[-1] == [0, 1, 2] * 3


@pytest.mark.parametrize("options", [PLAIN, InferenceOptions(dtype="fp32")])
def test_guided_chunk_continuation(tiny_cfg, tiny_policy, options):
    """Real-time chunking in both engines: weight 0 is today's chunk bit for bit; a large weight
    reproduces the frozen prefix; the guided steps reuse the chunk's keys/values."""
    from tvfdit.flow import ChunkPrefix

    policy = _perturbed(tiny_policy)
    engine = InferenceEngine(policy, options)
    obs, ids = next(_stream(tiny_cfg, 1))
    fids = ids if options.reuse_frames else None
    h, a = tiny_cfg.chunk_size, tiny_cfg.action_dim
    prev = 0.5 * torch.sin(torch.linspace(0, 3, 20))[None, :, None].expand(1, 20, a).contiguous()
    today = engine.sample_actions(obs, torch.Generator().manual_seed(0), frame_ids=fids)
    zero = ChunkPrefix(prev, delay=4, max_guidance=0.0)
    same = engine.sample_actions(obs, torch.Generator().manual_seed(0), frame_ids=fids, prefix=zero)
    assert torch.equal(same, today)
    strong = ChunkPrefix(prev, delay=4, max_guidance=10.0)
    guided = engine.sample_actions(obs, torch.Generator().manual_seed(0), frame_ids=fids, prefix=strong)
    assert guided.shape == (1, h, a)
    assert (guided[0, :4] - prev[0, :4]).abs().max() < 0.03 < (today[0, :4] - prev[0, :4]).abs().max()
    # the policy's own sampler agrees with the engine's
    ref = policy.sample_actions(obs, torch.Generator().manual_seed(0), prefix=strong)
    assert torch.allclose(ref, guided, atol=1e-4)
    with torch.inference_mode(), pytest.raises(RuntimeError, match="no_grad"):
        engine.sample_actions(obs, torch.Generator().manual_seed(0), frame_ids=fids, prefix=strong)
