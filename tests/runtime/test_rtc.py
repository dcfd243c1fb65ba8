"""Real-time chunking in the runtime: the buffer's measured delay and prefix, the runner's and the
rollout's requests, the model input's optional fields, and the server's backward-compatible wire."""

import numpy as np
import pytest

from tvfdit.config import ConfigError
from tvfdit.runtime.async_runner import AsyncPolicyRunner, RunnerConfig
from tvfdit.runtime.ensemble import ChunkBuffer, EnsembleConfig
from tvfdit.runtime.fakes import FakeModel
from tvfdit.runtime.spec import ObservationError, validate_model_input

from .helpers import CountingRobot, small_spec
from .test_async_runner import wait_for
from .test_server import model_input, serve


def _chunk(stamp, h=8, a=3):
    out = np.zeros((h, a), np.float32)
    out[:, 0] = stamp + np.arange(h)
    return out


def test_buffer_measures_the_delay_and_gives_the_newest_chunks_remaining_actions():
    buf = ChunkBuffer(8, 3, EnsembleConfig(mode="rtc"))
    assert buf.prefix(0) is None and buf.delay_estimate() == 0
    assert buf.add(0, _chunk(0)) == 0  # arrived before tick 0 ran
    for k in range(3):
        buf.action(k)
    assert buf.add(1, _chunk(1)) == 2  # stamped 1, ticks 1 and 2 already ran: a delay of 2
    assert buf.delay_estimate() == 2
    actions, delay = buf.prefix(3)
    assert delay == 2 and actions.shape == (6, 3) and list(actions[:, 0]) == [3, 4, 5, 6, 7, 8]
    assert buf.action(3).stamps == (1,) and buf.action(4).action[0] == 4  # rtc executes the newest chunk
    assert buf.prefix(9) is None  # the newest chunk covers ticks 1..8
    buf.clear()
    assert buf.delay_estimate() == 0


def test_runner_sends_the_previous_chunk_and_the_measured_delay():
    spec = small_spec(chunk_size=16)
    seen = []

    def infer(model_input):
        seen.append(model_input)
        return model(model_input)

    model = FakeModel(spec, latency_s=0.05)  # several 10 ms ticks per chunk
    robot = CountingRobot()
    with AsyncPolicyRunner(infer, spec, RunnerConfig(ensemble=EnsembleConfig(mode="rtc"))) as runner:
        import time

        for k in range(40):
            runner.observe(k, robot.observe())
            runner.action(k)
            time.sleep(0.01)
        wait_for(lambda: len(seen) >= 3)
        stats = runner.stats()
    assert "previous_actions" not in seen[0]  # nothing to continue yet
    later = [m for m in seen[1:] if "previous_actions" in m]
    assert later, "no request carried the previous chunk"
    for m in later:
        prev, tick = m["previous_actions"], m["tick"]
        assert prev.shape[1] == 14 and prev[0, 0] == tick  # the fake's row for that very tick
        assert m["delay"] >= 1  # measured from the arrivals, not configured
    assert stats.delay_ticks >= 1


def test_model_input_prefix_is_optional_and_checked():
    spec = small_spec(chunk_size=16)
    old = model_input(spec)
    assert "previous_actions" not in validate_model_input(old, spec)  # an old message is still fine
    prev = np.zeros((10, 14), np.float64)
    out = validate_model_input({**old, "previous_actions": prev, "delay": 3}, spec)
    assert out["previous_actions"].dtype == np.float32 and out["delay"] == 3
    for bad, match in [
        ({"previous_actions": prev}, "delay"),
        ({"delay": 2}, "previous_actions"),
        ({"previous_actions": np.zeros((17, 14)), "delay": 2}, "R <= 16"),
        ({"previous_actions": np.zeros((4, 13)), "delay": 2}, "A = 14"),
        ({"previous_actions": np.full((4, 14), np.nan), "delay": 2}, "not finite"),
        ({"previous_actions": prev, "delay": 17}, "0..16"),
        ({"previous_actions": prev, "delay": True}, "delay"),
    ]:
        with pytest.raises(ObservationError, match=match):
            validate_model_input({**old, **bad}, spec)


def test_server_accepts_old_messages_and_passes_the_prefix_on():
    from tvfdit.client import PolicyClient, ServerError

    spec = small_spec(chunk_size=16)
    seen = []

    def infer(obs):
        seen.append(obs)
        return np.zeros((16, 14), np.float32)

    with serve(infer, spec) as server, PolicyClient(server.uri) as client:
        assert client.metadata["protocol"] == 3
        client.infer(model_input(spec))  # protocol 2: no prefix fields
        assert "previous_actions" not in seen[-1] and "delay" not in seen[-1]
        prev = np.arange(20 * 14, dtype=np.float32).reshape(20, 14)[:9]
        client.infer({**model_input(spec), "previous_actions": prev, "delay": 4})
        assert np.array_equal(seen[-1]["previous_actions"], prev) and seen[-1]["delay"] == 4
        with pytest.raises(ServerError, match=r"bad_request: .*delay"):
            client.infer({**model_input(spec), "previous_actions": prev, "delay": -1})
        client.check_rtc("rtc")  # a protocol-3 server reads the fields
        client.metadata["protocol"] = 2  # an older server would ignore them
        client.check_rtc("temporal")
        with pytest.raises(ServerError, match="protocol 3"):
            client.runner(mode="rtc")


def test_policy_inference_passes_a_prefix_outside_inference_mode():
    import torch

    from tvfdit.flow import ChunkPrefix
    from tvfdit.runtime.policy_io import PolicyInference

    from .torch_fakes import FakeTorchPolicy

    class Guided(FakeTorchPolicy):
        def sample_actions(self, observation, generator=None, prefix=None):
            self.prefixes.append((prefix, torch.is_inference_mode_enabled()))
            return super().sample_actions(observation, generator)

    spec = small_spec(chunk_size=16)
    policy = Guided(spec)
    policy.prefixes = []
    infer = PolicyInference(policy, seed=0, max_guidance=7.0)
    obs = model_input(spec)
    infer(obs)
    prev = np.full((10, 14), 0.3, np.float32)
    infer({**obs, "previous_actions": prev, "delay": 5})
    (none, inference_mode), (prefix, guided_mode) = policy.prefixes
    assert none is None and inference_mode  # an unguided chunk: as before
    assert isinstance(prefix, ChunkPrefix) and not guided_mode  # autograd must be available
    assert prefix.delay == 5 and prefix.max_guidance == 7.0 and prefix.actions.shape == (1, 10, 14)
    assert torch.equal(prefix.actions[0], torch.from_numpy(prev))
    with pytest.raises(ValueError, match="max_guidance"):
        PolicyInference(policy, max_guidance=-1.0)


class _LineSim:
    """A sim whose 14 joints follow the command, for rollouts without MuJoCo."""

    object_names = ("cube",)

    def __init__(self):
        from types import SimpleNamespace

        from tvfdit.runtime.robot import aloha_description

        d = aloha_description(image_size=(16, 16))
        self.description = d
        self.config = SimpleNamespace(episode_len=30)
        self.spec = SimpleNamespace(stage_name=lambda stage: f"stage {stage}")
        self.success, self.max_reward = False, 0

    def failure_cause(self):
        return None

    def task_metrics(self):
        return {}

    def reset(self, seed):
        self.qpos = np.zeros(14, np.float32)

    def observe(self):
        img = np.zeros((16, 16, 3), np.uint8)
        return {"images": {c: img for c in ("top", "left_wrist", "right_wrist")}, "qpos": self.qpos.copy()}

    def act(self, action):
        self.qpos = np.asarray(action, np.float32)

    def end_effector_positions(self):
        return {"left": np.zeros(3), "right": np.zeros(3)}


def test_rollout_rtc_requests_carry_the_prefix_and_the_latency_as_delay():
    from tvfdit.eval.rollout import RolloutConfig, rollout

    spec = small_spec(chunk_size=16)
    seen = []

    def infer(m):
        seen.append(m)
        return np.full((16, 14), 0.01 * m["tick"], np.float32)

    cfg = RolloutConfig(prompt="", query_every=4, latency_ticks=3, ensemble=EnsembleConfig(mode="rtc"))
    result = rollout(_LineSim(), infer, spec, cfg, seed=0)
    assert [m["tick"] for m in seen] == [0, 4, 8, 12, 16, 20, 24, 28]
    assert "previous_actions" not in seen[0]
    for m in seen[1:]:  # the chunk of tick k - 4 arrived at k - 1: its rows from k, delay 3
        assert m["delay"] == 3 and m["previous_actions"].shape == (12, 14)
        assert np.allclose(m["previous_actions"], 0.01 * (m["tick"] - 4))
    assert result.holds == 3 and result.seam_jump == pytest.approx(0.04)  # each switch: 0.01 * 4
    with pytest.raises(ConfigError, match="query_every >= latency_ticks"):
        RolloutConfig(prompt="", query_every=2, latency_ticks=3, ensemble=EnsembleConfig(mode="rtc"))
