"""The real ``tiny`` TVF-DiT policy (random weights) through the server and the control loop."""

import json

import numpy as np
import pytest

from tvfdit.client import PolicyClient
from tvfdit.runtime.async_runner import AsyncPolicyRunner, RunnerConfig
from tvfdit.runtime.control_loop import ControlLoop
from tvfdit.runtime.robot import KinematicSimRobot, aloha_description
from tvfdit.runtime.server import PolicyServer, ServerConfig, ServerThread

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def tiny():
    from tvfdit.config import get_preset
    from tvfdit.models.policy import TVFDiTPolicy

    policy = TVFDiTPolicy(get_preset("tiny", weights="random"))
    d = aloha_description()
    policy.set_normalization(
        {"min": np.asarray(d.joint_low, np.float32), "max": np.asarray(d.joint_high, np.float32)}
    )
    return policy


def observation(spec, seed=0):
    rng = np.random.default_rng(seed)
    images = {
        c: rng.integers(0, 256, (spec.n_frames, *spec.image_size, 3), dtype=np.uint8) for c in spec.cameras
    }
    return {"images": images, "prompt": "insert the brush into the tube", "tick": 3}


def test_tiny_policy_server_round_trip_equals_in_process(tiny):
    from tvfdit.runtime.policy_io import PolicyInference

    local = PolicyInference(tiny, seed=0)
    obs = observation(local.spec)
    expected = local(obs)
    assert expected.shape == (32, 14) and np.all(np.isfinite(expected))
    server = PolicyServer(PolicyInference(tiny, seed=0), local.spec, ServerConfig(port=0))
    with ServerThread(server) as running, PolicyClient(running.uri) as client:
        assert client.spec == local.spec and client.metadata["image_size"] == [112, 112]
        reply = client.infer(obs)
    np.testing.assert_allclose(reply["actions"], expected, rtol=0, atol=1e-6)
    assert reply["timing"]["infer_ms"] > 0


def test_tiny_policy_drives_the_sim_through_the_control_loop(tiny):
    from tvfdit.runtime.policy_io import PolicyInference

    infer = PolicyInference(tiny, seed=0)
    spec = infer.spec
    robot = KinematicSimRobot(aloha_description(cameras=spec.cameras, image_size=spec.image_size))
    records = []
    loop = ControlLoop(
        robot, AsyncPolicyRunner(infer, spec, RunnerConfig(prompt="pick")), on_tick=records.append
    )
    stats = loop.run(duration_s=2.0)
    assert stats.runner.inferences >= 1 and stats.sources.get("chunk", 0) > 0
    assert sum(stats.sources.values()) == stats.ticks == len(records)
    d = robot.description
    for r in records:
        if r.command is not None:
            assert np.all(r.command >= np.asarray(d.joint_low) - 1e-6) and np.all(
                r.command <= np.asarray(d.joint_high) + 1e-6
            )


def test_tvfdit_run_with_a_checkpoint(tiny, tmp_path, capsys):
    from tvfdit.cli import main

    tiny.save_pretrained(tmp_path / "ckpt")
    argv = ["run", "--robot", "sim", "--checkpoint", str(tmp_path / "ckpt"), "--seconds", "1.5", "--json"]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["ticks"] >= 20 and out["sources"].get("chunk", 0) > 0


def test_warm_up_leaves_the_chunks_of_a_cold_start(tiny, tmp_path):
    """After warm_up, the engine's chunks are a cold start's (own noise generator, no frames kept),
    and it encoded both shapes: all frames, then only the new one per camera."""
    from tvfdit.runtime.policy_io import load_inference

    tiny.save_pretrained(tmp_path / "ckpt")
    cold, warm = load_inference(tmp_path / "ckpt", seed=3), load_inference(tmp_path / "ckpt", seed=3)
    assert warm.warm_up("pick") > 0
    n_cams = len(warm.spec.cameras)
    assert warm.policy.frames_encoded == (warm.spec.n_frames + 1) * n_cams
    for seed in (0, 1):
        obs = observation(cold.spec, seed)
        np.testing.assert_array_equal(warm(obs), cold(obs))


def test_warm_up_uses_a_deployment_checkpoints_prompt_and_names_an_unknown_one(tiny, tmp_path):
    from tvfdit.runtime.policy_io import load_inference

    tiny.save_pretrained(tmp_path / "deploy", deploy_prompts=["pick the cube"])
    infer = load_inference(tmp_path / "deploy")
    assert infer.default_prompt() == "pick the cube"
    assert infer.warm_up() > 0  # None: the prompt it was exported with
    with pytest.raises(ValueError, match="unknown to this deployment checkpoint"):
        infer.warm_up("stack the cups")


def test_tvfdit_run_stops_before_the_loop_on_an_unknown_prompt(tiny, tmp_path, capsys):
    from tvfdit.cli import main

    tiny.save_pretrained(tmp_path / "deploy", deploy_prompts=["pick the cube"])
    argv = ["run", "--checkpoint", str(tmp_path / "deploy"), "--prompt", "stack", "--seconds", "1"]
    assert main(argv) == 1
    out = capsys.readouterr()
    assert "unknown to this deployment checkpoint" in out.err and "robot:" not in out.out


def test_tvfdit_run_drives_the_mujoco_aloha(tiny, tmp_path, capsys):
    pytest.importorskip("mujoco")
    from tvfdit.cli import main

    tiny.save_pretrained(tmp_path / "ckpt")
    argv = ["run", "--robot", "aloha", "--task", "transfer_cube", "--checkpoint", str(tmp_path / "ckpt"),
            "--fovy", "top=45", "--seconds", "3", "--json",
            "--max-watchdog-share", "1"]  # the tiny CPU policy on a loaded machine may hold; tested elsewhere  # fmt: skip
    assert main(argv) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert any(line.startswith("robot: AlohaSim (transfer_cube") and "'top': 45.0" in line for line in lines)
    out = json.loads(lines[-1])
    assert out["ticks"] > 0 and out["sources"].get("chunk", 0) > 0
    assert out["success"] is False and 0 <= out["reward"] <= out["max_reward"] <= 4
    with pytest.raises(SystemExit, match="runs at --rate 50 only"):
        main([*argv, "--rate", "10"])


def test_engine_behind_the_runtime_encodes_only_new_frames(tiny):
    """The robot's path (InferenceEngine behind PolicyInference) equals the plain policy and re-encodes
    only the frame that entered the history."""
    import copy

    from tvfdit.models.inference import InferenceEngine, InferenceOptions
    from tvfdit.runtime.policy_io import PolicyInference

    plain = PolicyInference(copy.deepcopy(tiny), seed=0)
    engine = InferenceEngine(copy.deepcopy(tiny), InferenceOptions(dtype="fp32"))
    fast = PolicyInference(engine, seed=0)
    assert fast.spec == plain.spec
    spec = plain.spec
    rng = np.random.default_rng(0)
    frames = {c: rng.integers(0, 256, (6, *spec.image_size, 3), dtype=np.uint8) for c in spec.cameras}
    for k in range(4):  # the history slides by one frame per step
        obs = {
            "images": {c: frames[c][k : k + 3] for c in spec.cameras},
            "prompt": "transfer the cube",
            "tick": k,
        }
        np.testing.assert_allclose(fast(obs), plain(obs), rtol=0, atol=1e-4)
    assert engine.frames_encoded == 9 + 3 * 3


def test_model_threads_leave_a_core_to_the_loop(monkeypatch):
    import torch

    from tvfdit.runtime import policy_io

    before = torch.get_num_threads()
    try:
        monkeypatch.setattr(policy_io.os, "cpu_count", lambda: 8)
        assert policy_io.set_model_threads() == 7 and torch.get_num_threads() == 7
        monkeypatch.setattr(policy_io.os, "cpu_count", lambda: 1)
        assert policy_io.set_model_threads() == 1
        assert policy_io.set_model_threads(3) == 3 and torch.get_num_threads() == 3
        with pytest.raises(ValueError, match="model threads must be >= 1"):
            policy_io.set_model_threads(0)
    finally:
        torch.set_num_threads(before)


def test_tvfdit_run_restores_torchs_threads(tiny, tmp_path, capsys):
    import torch

    from tvfdit.cli import main

    before = torch.get_num_threads()
    tiny.save_pretrained(tmp_path / "ckpt")
    assert main(["run", "--checkpoint", str(tmp_path / "ckpt"), "--seconds", "0.2", "--threads", "1"]) == 0
    assert "model threads: 1\n" in capsys.readouterr().out and torch.get_num_threads() == before
