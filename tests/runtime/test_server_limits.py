"""The policy server's admission, fairness, bounds and error kinds (issue 19, items 6-8), on 127.0.0.1."""

import contextlib
import threading
import time

import numpy as np
import pytest
from websockets.exceptions import ConnectionClosedError, InvalidStatus
from websockets.protocol import State
from websockets.sync.client import connect

from tvfdit.client import PolicyClient, ServerError, health
from tvfdit.runtime.fakes import FakeModel
from tvfdit.runtime.policy_io import PolicyInference
from tvfdit.runtime.server import PolicyServer, ServerConfig, ServerThread
from tvfdit.runtime.spec import PolicySpec, request_bytes
from tvfdit.runtime.wire import pack, unpack

from .helpers import small_spec
from .test_server import model_input
from .torch_fakes import FakeTorchPolicy


def serve(infer, spec, **config):
    return ServerThread(PolicyServer(infer, spec, ServerConfig(host="127.0.0.1", port=0, **config)))


def wait_until(predicate, timeout_s=5.0):
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError("condition not reached in time")
        time.sleep(0.005)


@contextlib.contextmanager
def raw(uri):
    """A bare websocket past the metadata, for requests the client would not send."""
    with connect(uri, compression=None, max_size=None) as ws:
        assert unpack(ws.recv(10))["type"] == "metadata"
        yield ws


# ---- admission --------------------------------------------------------------------------------


def test_connection_cap_refuses_with_a_reason_and_keeps_the_robot_slot():
    spec = small_spec()
    with serve(FakeModel(spec), spec, max_connections=2) as server:
        a, b = PolicyClient(server.uri), PolicyClient(server.uri)
        with pytest.raises(
            ServerError, match=r"overloaded: .* 2 connections already .*--max-connections"
        ) as info:
            PolicyClient(server.uri)
        assert info.value.code == "overloaded"
        with connect(server.uri, compression=None) as ws:  # the websocket close says why, too
            assert unpack(ws.recv(10))["code"] == "overloaded"
            with pytest.raises(ConnectionClosedError) as closed:
                ws.recv(10)
            assert closed.value.rcvd.code == 1013 and "2 connections already" in closed.value.rcvd.reason
        with PolicyClient(server.uri, priority=True) as robot:  # reserved, outside the cap
            assert robot.priority and robot.infer(model_input(spec))["actions"].shape == (32, 14)
            with pytest.raises(ServerError, match="priority connection\\(s\\) are taken"):
                PolicyClient(server.uri, priority=True)
        assert a.ping()["type"] == "pong" and health(server.health_url)["refused"] == 3
        a.close()
        wait_until(lambda: server.server.health()["active"] == 1)
        with PolicyClient(server.uri) as c:  # a freed slot is given again
            assert c.ping()["type"] == "pong" and not c.priority
        b.close()


def test_priority_token_is_checked():
    spec = small_spec()
    with serve(FakeModel(spec), spec, priority_token="robot-secret") as server:
        with pytest.raises(ServerError, match="wrong priority token") as info:
            PolicyClient(server.uri, priority=True)
        assert info.value.code == "refused"
        with PolicyClient(server.uri, priority_token="robot-secret") as robot:
            assert robot.priority


def test_browser_origins_are_refused_unless_allowed():
    spec = small_spec()
    with serve(FakeModel(spec), spec, allowed_origins=("http://localhost:3000",)) as server:
        with pytest.raises(InvalidStatus) as info:
            connect(server.uri, origin="http://evil.example")
        assert info.value.response.status_code == 403
        assert b"--allow-origin http://evil.example" in info.value.response.body
        with connect(server.uri, origin="http://localhost:3000", compression=None) as ws:
            assert unpack(ws.recv(10))["type"] == "metadata"
        with PolicyClient(server.uri) as client:  # a program sends no Origin
            assert client.ping()["type"] == "pong"
    with serve(FakeModel(spec), spec) as server, pytest.raises(InvalidStatus):
        connect(server.uri, origin="http://localhost:3000")  # none allowed by default


def test_metadata_has_no_checkpoint_path(tmp_path, monkeypatch):
    from tvfdit.cli import main
    from tvfdit.runtime import policy_io

    spec = small_spec()
    monkeypatch.setattr(policy_io, "load_inference", lambda *a, **k: PolicyInference(FakeTorchPolicy(spec)))
    monkeypatch.setattr(PolicyInference, "warm_up", lambda self, prompt=None: 0.0)
    seen = {}
    monkeypatch.setattr(PolicyServer, "serve_forever", lambda self: seen.update(self.metadata))
    assert main(["serve", "--checkpoint", str(tmp_path / "secret-dir" / "ckpt"), "--port", "0"]) == 0
    assert seen["type"] == "metadata" and seen["cameras"] == list(spec.cameras)
    assert not any("secret-dir" in str(v) for v in seen.values()) and "checkpoint" not in seen


# ---- bounded buffering ------------------------------------------------------------------------


def test_message_limit_defaults_to_the_policys_observation_size():
    real = PolicySpec()  # 3 cameras x 3 frames x 224 px
    limit = PolicyServer(FakeModel(real), real).max_message_bytes
    assert 1.3 * 2**20 < request_bytes(real) < limit == 2 * request_bytes(real) < 3 * 2**20
    spec = small_spec()
    with serve(FakeModel(spec), spec) as server:
        limit = server.server.max_message_bytes
        with PolicyClient(server.uri) as client:
            assert client.max_message_bytes == limit
            assert client.infer(model_input(spec))["actions"].shape == (32, 14)  # a full one fits
            oversized = {**model_input(spec), "padding": np.zeros(limit, np.uint8)}
            with pytest.raises(ServerError, match="code 1009"):
                client.request({"type": "infer", "observation": oversized}, check_size=False)
        with PolicyClient(server.uri) as client:
            assert client.ping()["type"] == "pong"


# ---- fairness and priority --------------------------------------------------------------------


def test_a_flooding_connection_queues_at_most_one_request_ahead_of_another():
    spec, gate = small_spec(), threading.Event()
    model = FakeModel(spec, gate=gate)
    with serve(model, spec) as server, raw(server.uri) as flooder, raw(server.uri) as other:
        for k in range(100, 106):  # pipelined, without waiting for replies
            flooder.send(pack({"type": "infer", "observation": model_input(spec, tick=k), "id": k}))
        wait_until(lambda: server.server.health()["busy"])  # the model runs tick 100, held by the gate
        other.send(pack({"type": "infer", "observation": model_input(spec, tick=1), "id": 1}))
        wait_until(lambda: server.server.health()["waiting"] == 1)
        gate.set()
        assert unpack(other.recv(10))["tick"] == 1
        for k in range(100, 106):
            assert unpack(flooder.recv(10))["id"] == k
    ticks = [c[0] for c in model.calls]
    assert ticks == [100, 1, 101, 102, 103, 104, 105]


def test_the_priority_connection_goes_before_waiting_clients():
    spec, gate = small_spec(), threading.Event()
    model = FakeModel(spec, gate=gate)
    with serve(model, spec) as server, contextlib.ExitStack() as stack:
        flooders = [stack.enter_context(raw(server.uri)) for _ in range(3)]
        health = server.server.health
        for i, ws in enumerate(flooders):
            for k in range(3):
                ws.send(pack({"type": "infer", "observation": model_input(spec, tick=100 * (i + 1) + k)}))
            wait_until(lambda i=i: health()["busy"] and health()["waiting"] == i)  # one runs, the rest wait
        with PolicyClient(server.uri, priority=True) as robot:
            reply = {}
            t = threading.Thread(target=lambda: reply.update(robot.infer(model_input(spec, tick=1))))
            t.start()
            wait_until(lambda: health()["waiting"] == 3)
            gate.set()
            t.join(10)
        assert reply["tick"] == 1
        for ws in flooders:
            for _ in range(3):
                unpack(ws.recv(10))
    ticks = [c[0] for c in model.calls]
    assert ticks[:2] == [100, 1]  # behind only the request the model was running
    assert sorted(ticks[2:]) == [101, 102, 200, 201, 202, 300, 301, 302]


def test_the_request_of_a_client_that_left_is_not_run():
    spec, gate = small_spec(), threading.Event()
    model = FakeModel(spec, gate=gate)
    with serve(model, spec) as server, raw(server.uri) as stays:
        stays.send(pack({"type": "infer", "observation": model_input(spec, tick=1)}))
        wait_until(lambda: server.server.health()["busy"])
        with raw(server.uri) as leaves:
            leaves.send(pack({"type": "infer", "observation": model_input(spec, tick=2)}))
            wait_until(lambda: server.server.health()["waiting"] == 1)
        conns = server.server._server.connections
        wait_until(lambda: sum(c.state is State.OPEN for c in conns) == 1)  # the server saw it leave
        gate.set()
        assert unpack(stays.recv(10))["tick"] == 1
        assert request(stays, {"type": "infer", "observation": model_input(spec, tick=3)})["tick"] == 3
    assert [c[0] for c in model.calls] == [1, 3]


# ---- error kinds and checks on what goes out --------------------------------------------------


def request(ws, message):
    ws.send(pack(message))
    return unpack(ws.recv(10))


def test_absurd_state_is_a_bad_request_not_nan_actions():
    spec = small_spec(state_dim=14)
    policy = FakeTorchPolicy(spec)  # adds the state's sum to every action: 3e38 * 14 overflows
    with serve(PolicyInference(policy), spec) as server, raw(server.uri) as ws:
        for state in (np.full(14, 3e38, np.float32), np.full(14, 1e300), np.full(14, np.nan, np.float32)):
            reply = request(
                ws, {"type": "infer", "observation": {**model_input(spec), "state": state}, "id": 3}
            )
            assert reply["type"] == "error" and reply["code"] == "bad_request" and reply["id"] == 3
            assert "observation['state'][0]" in reply["error"] and "robot units" in reply["error"]
        ok = request(
            ws, {"type": "infer", "observation": {**model_input(spec), "state": np.zeros(14, np.float32)}}
        )
        assert ok["type"] == "actions" and np.isfinite(ok["actions"]).all()
    assert len(policy.seen) == 1  # the bad states never reached the model


def test_non_finite_output_is_never_sent():
    spec = small_spec()
    nan_at_row_3 = lambda obs: np.where(np.arange(32)[:, None] == 3, np.nan, np.zeros((32, 14), np.float32))  # noqa: E731
    with serve(nan_at_row_3, spec) as server, PolicyClient(server.uri) as client:
        with pytest.raises(ServerError, match="14 non-finite actions of 448 \\(first at row 3") as info:
            client.infer(model_input(spec))
        assert info.value.code == "inference_failed"


@pytest.mark.parametrize("tick", [1e30, 2**63, -1e19, 7.5, "7", True])
def test_bad_tick_is_a_bad_request_and_the_connection_survives(tick):
    spec = small_spec()
    with serve(FakeModel(spec), spec) as server, raw(server.uri) as ws:
        reply = request(ws, {"type": "infer", "observation": model_input(spec, tick=tick), "id": "a"})
        assert (reply["type"], reply["code"], reply["id"]) == ("error", "bad_request", "a")
        assert "observation['tick']" in reply["error"]
        assert request(ws, {"type": "infer", "observation": model_input(spec, tick=5)})["tick"] == 5


def test_echo_fields_are_checked_before_use():
    spec = small_spec()
    with serve(FakeModel(spec), spec) as server, raw(server.uri) as ws:
        for rid in (1.5, [1, 2], {"a": 1}, "x" * 129, True):
            reply = request(ws, {"type": "ping", "id": rid})
            assert reply["code"] == "bad_request" and "'id'" in reply["error"] and reply["id"] is None
        assert request(ws, {"type": "ping", "id": 2**63 - 1})["id"] == 2**63 - 1
        assert request(ws, {"type": "infer", "observation": model_input(spec, tick=2.0)})["tick"] == 2


def test_input_errors_raised_inside_the_model_are_bad_requests():
    from tvfdit.models.inputs import ObservationError

    class Deployed(FakeTorchPolicy):
        def sample_actions(self, observation, generator=None):
            raise ObservationError("prompt(s) ['fly'] unknown to this deployment checkpoint")

    spec = small_spec()
    with serve(PolicyInference(Deployed(spec)), spec) as server, PolicyClient(server.uri) as client:
        with pytest.raises(ServerError, match="bad_request: prompt\\(s\\) \\['fly'\\] unknown") as info:
            client.infer(model_input(spec))
        assert info.value.code == "bad_request"
    with serve(FakeModel(spec, fail_at=0), spec) as server, PolicyClient(server.uri) as client:
        with pytest.raises(ServerError) as info:  # the model's own failure stays the server's fault
            client.infer(model_input(spec))
        assert info.value.code == "inference_failed"


# ---- the client after a timeout ---------------------------------------------------------------


def test_client_discards_the_late_reply_after_a_timeout():
    spec = small_spec()
    # margins for a loaded machine: an ordinary reply well within the timeout, the late one well after
    slow_first = FakeModel(spec, latency_s=lambda index, tick: 1.2 if index == 0 else 0.0)
    with serve(slow_first, spec) as server, PolicyClient(server.uri, timeout_s=0.6) as client:
        with pytest.raises(ServerError, match=r"no reply .* within 0.6 s") as info:
            client.infer(model_input(spec, tick=1))
        assert info.value.code == "timeout"
        time.sleep(0.9)  # the late reply to tick 1 is on its way
        assert client.infer(model_input(spec, tick=2))["tick"] == 2  # not tick 1's chunk
        assert client.infer(model_input(spec, tick=3))["tick"] == 3
        assert client.late_replies == 1


# ---- the server refuses what the robot would refuse (issue 31, item 3) ------------------------


def test_action_limits_numerics():
    from tvfdit.runtime.spec import ActionLimits

    lim = ActionLimits((-1.0, 0.0), (1.0, 4.0), margin=0.25)
    lo, hi = lim.bounds()
    np.testing.assert_allclose(lo, [-1.5, -1.0]) and np.testing.assert_allclose(hi, [1.5, 5.0])
    assert lim.problem(np.array([[1.5, 5.0], [-1.5, -1.0]]), "x") is None  # the edges pass
    msg = lim.problem(np.array([[0.0, 0.0], [0.0, 5.01]]), "the chunk")
    assert "1 values beyond the robot's joint limits widened by 0.25" in msg and "5.01 at joint 1" in msg
    assert "joint 0" in lim.problem(np.array([np.nan, 0.0]), "x")  # NaN is never inside
    with pytest.raises(ValueError, match="low must be <= high"):
        ActionLimits((1.0,), (0.0,))


def test_absurd_model_output_is_inference_failed_not_a_success():
    from tvfdit.runtime.robot import aloha_description
    from tvfdit.runtime.spec import ActionLimits

    spec = small_spec()
    huge = lambda obs: np.full((32, 14), 1e30, np.float32)  # noqa: E731  finite, absurd
    limits = ActionLimits.of_robot(aloha_description())
    with serve(huge, spec, action_limits=limits) as server, PolicyClient(server.uri) as client:
        with pytest.raises(ServerError, match=r"448 values beyond the aloha joint limits .* none were sent") as info:
            client.infer(model_input(spec))
        assert info.value.code == "inference_failed"
    fine = lambda obs: np.zeros((32, 14), np.float32)  # noqa: E731
    with serve(fine, spec, action_limits=limits) as server, PolicyClient(server.uri) as client:
        assert client.infer(model_input(spec))["actions"].shape == (32, 14)


def test_absurd_previous_actions_are_a_bad_request():
    from tvfdit.runtime.robot import aloha_description
    from tvfdit.runtime.spec import ActionLimits

    spec = small_spec()
    seen = []
    model = lambda obs: seen.append(obs) or np.zeros((32, 14), np.float32)  # noqa: E731
    limits = ActionLimits.of_robot(aloha_description())
    with serve(model, spec, action_limits=limits) as server, raw(server.uri) as ws:
        for prefix in (np.full((5, 14), 1e6, np.float32), np.full((5, 14), -40.0, np.float32)):
            obs = {**model_input(spec), "previous_actions": prefix, "delay": 2}
            reply = request(ws, {"type": "infer", "observation": obs})
            assert reply["type"] == "error" and reply["code"] == "bad_request"
            assert "observation['previous_actions'] has 70 values beyond the aloha joint limits" in reply["error"]
        ok = {**model_input(spec), "previous_actions": np.zeros((5, 14), np.float32), "delay": 2}
        assert request(ws, {"type": "infer", "observation": ok})["type"] == "actions"
    assert len(seen) == 1  # the absurd prefixes never reached the model


def test_limits_that_do_not_fit_the_policy_are_refused_at_start():
    from tvfdit.runtime.spec import ActionLimits

    with pytest.raises(ValueError, match="cover 2 joints, the policy outputs 14"):
        PolicyServer(FakeModel(small_spec()), small_spec(), ServerConfig(action_limits=ActionLimits((0, 0), (1, 1))))


def test_serve_takes_the_checkpoints_action_range_or_a_robots_limits():
    import torch

    from tvfdit.cli.serve import action_limits

    class Bounds:
        def action_bounds(self):
            return torch.tensor([-1.0, 0.0]), torch.tensor([1.0, 2.0])

    class Engine:
        policy = Bounds()

    data = action_limits(None, None, Engine())
    assert data.low == (-1.0, 0.0) and data.high == (1.0, 2.0) and data.margin == 0.5
    assert "training data" in data.source
    robot = action_limits("cobotmagic", 0.1, Engine())
    assert len(robot.low) == 14 and robot.margin == 0.1 and "joint limits" in robot.source
