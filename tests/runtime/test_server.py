"""Policy server round trips on 127.0.0.1 (ephemeral port); every server stops with its test."""

import threading
import time

import numpy as np
import pytest
from websockets.exceptions import ConnectionClosedError
from websockets.sync.client import connect

from tvfdit.client import PolicyClient, ServerError, health
from tvfdit.runtime.fakes import FakeModel
from tvfdit.runtime.policy_io import PolicyInference
from tvfdit.runtime.server import PolicyServer, ServerConfig, ServerThread
from tvfdit.runtime.wire import pack, unpack

from .helpers import small_spec
from .torch_fakes import FakeTorchPolicy


def model_input(spec, seed=0, tick=7):
    rng = np.random.default_rng(seed)
    images = {
        c: rng.integers(0, 256, (spec.n_frames, *spec.image_size, 3), dtype=np.uint8) for c in spec.cameras
    }
    return {"images": images, "prompt": "put the tube in the rack", "tick": tick}


def serve(infer, spec, **config):
    return ServerThread(
        PolicyServer(infer, spec, ServerConfig(host="127.0.0.1", port=0, **config), label="fake")
    )


def test_round_trip_equals_in_process_inference():
    spec = small_spec(state_dim=14)
    policy = FakeTorchPolicy(spec)
    obs = {**model_input(spec), "state": np.linspace(-1, 1, 14, dtype=np.float32)}
    local = PolicyInference(policy, seed=0)(obs)
    with serve(PolicyInference(policy, seed=0), spec) as server, PolicyClient(server.uri) as client:
        meta = client.metadata
        assert meta["cameras"] == list(spec.cameras) and meta["image_size"] == [16, 16]
        assert (meta["action_dim"], meta["chunk_size"], meta["control_hz"], meta["label"]) == (
            14,
            32,
            50.0,
            "fake",
        )
        assert meta["protocol"] == 3 and meta["priority"] is False
        assert client.spec == spec
        reply = client.infer(obs)
    assert reply["actions"].dtype == np.float32 and reply["actions"].shape == (32, 14)
    np.testing.assert_array_equal(reply["actions"], local)  # bit-identical through the wire
    assert reply["tick"] == 7 and set(reply["timing"]) == {"decode_ms", "queue_ms", "infer_ms", "server_ms"}
    assert reply["id"] == 1  # the client's first request id, echoed
    assert reply["timing"]["server_ms"] >= reply["timing"]["infer_ms"] > 0
    seen = policy.seen[-1]["images"]["top"]  # (B, T, 3, H, W) built from (T, H, W, 3)
    np.testing.assert_array_equal(seen[0].permute(0, 2, 3, 1).numpy(), obs["images"]["top"])


def test_errors_get_replies_and_the_connection_keeps_serving():
    spec = small_spec()
    good = pack({"type": "infer", "observation": model_input(spec)})
    bad_messages = {
        b"\xc1\x00garbage": "not valid msgpack",
        pack([1, 2, 3]): "must be a map with a 'type'",
        pack({"type": "teleport"}): "unknown request type 'teleport'",
        pack({"type": "infer", "observation": {"images": {}}}): "lacks cameras",
        pack({"type": "infer", "observation": {**model_input(spec), "prompt": 5}}): "prompt",
    }
    with serve(FakeModel(spec), spec) as server, connect(server.uri, compression=None) as ws:
        assert unpack(ws.recv(10))["type"] == "metadata"
        for message, why in bad_messages.items():
            ws.send(message)
            reply = unpack(ws.recv(10))
            assert reply["type"] == "error" and why in reply["error"] and "server_ms" in reply["timing"]
        ws.send("a text frame")
        assert "binary msgpack" in unpack(ws.recv(10))["error"]
        ws.send(good)
        assert unpack(ws.recv(10))["actions"][0, 0] == 7  # same connection, still serving
        ws.send(pack({"type": "ping"}))
        assert unpack(ws.recv(10))["type"] == "pong"
        assert health(server.health_url)["errors"] == len(bad_messages) + 1


def test_model_failure_is_an_error_reply():
    spec = small_spec()
    with serve(FakeModel(spec, fail_at=1), spec) as server, PolicyClient(server.uri) as client:
        client.infer(model_input(spec))
        with pytest.raises(ServerError, match="inference_failed: RuntimeError: fake model failure on call 1"):
            client.infer(model_input(spec))
        assert client.ping()["type"] == "pong"


def test_token_is_required_when_set_and_health_is_open():
    spec = small_spec()
    with serve(FakeModel(spec), spec, token="s3cret") as server:
        for token in (None, "wrong"):
            with pytest.raises(ServerError, match="HTTP 401 missing or wrong token"):
                PolicyClient(server.uri, token=token)
        assert health(server.health_url)["status"] == "ok"  # health needs no token
        with PolicyClient(server.uri, token="s3cret") as client:
            assert client.infer(model_input(spec))["actions"].shape == (32, 14)


def test_oversized_message_is_refused_and_the_server_keeps_serving():
    spec = small_spec()
    huge = {"type": "infer", "observation": {**model_input(spec), "padding": np.zeros(40_000, np.uint8)}}
    with serve(FakeModel(spec), spec, max_message_bytes=32 * 1024) as server:
        with PolicyClient(server.uri) as client:
            with pytest.raises(ServerError, match="exceeds the server's limit of 32768"):
                client.request(huge)  # refused before sending
            with pytest.raises(ServerError, match="code 1009"):
                client.request(huge, check_size=False)  # the server closes with 'message too big'
        with connect(server.uri, compression=None, max_size=None) as ws:
            ws.recv(10)
            ws.send(pack(huge))
            with pytest.raises(ConnectionClosedError) as info:
                ws.recv(10)
            assert info.value.rcvd.code == 1009 and "exceeds limit of 32768" in info.value.rcvd.reason
        with PolicyClient(server.uri) as client:  # a new connection is served as before
            assert client.infer(model_input(spec))["actions"].shape == (32, 14)


def test_event_loop_keeps_answering_while_the_model_runs():
    spec, gate = small_spec(), threading.Event()
    with serve(FakeModel(spec, gate=gate), spec) as server:
        slow = PolicyClient(server.uri)
        reply = {}
        worker = threading.Thread(target=lambda: reply.update(slow.infer(model_input(spec))))
        worker.start()
        time.sleep(0.1)  # the model is now blocked on the gate
        with PolicyClient(server.uri) as other:
            assert other.ping()["type"] == "pong"
        assert health(server.health_url)["status"] == "ok"
        assert worker.is_alive()
        gate.set()
        worker.join(10)
        assert reply["actions"].shape == (32, 14) and reply["timing"]["infer_ms"] >= 100
        slow.close()


def test_client_runner_has_the_same_semantics_as_in_process():
    spec = small_spec()
    with serve(FakeModel(spec, latency_s=0.01), spec) as server, PolicyClient(server.uri) as client:
        runner = client.runner(mode="newest")
        img = np.zeros((*spec.image_size, 3), np.uint8)
        obs = {"images": dict.fromkeys(spec.cameras, img), "qpos": np.zeros(14, np.float32)}
        results = []
        with runner:
            for k in range(40):
                runner.observe(k, obs)
                results.append(runner.action(k))
                time.sleep(0.02)
        chunked = [r for r in results if r.source == "chunk"]
        assert len(chunked) > 20 and all(r.action[0] == r.tick and r.tick > r.stamps[0] for r in chunked)
        assert runner.stats().stale_actions > 0


def test_config_validation():
    with pytest.raises(ValueError, match="port=70000"):
        ServerConfig(port=70000)
    with pytest.raises(ValueError, match="token is empty"):
        ServerConfig(token="")
    with pytest.raises(ValueError, match="priority_token is empty"):
        ServerConfig(priority_token="")
    with pytest.raises(ValueError, match="max_connections=0 must be >= 1"):
        ServerConfig(max_connections=0)
    with pytest.raises(ValueError, match="allowed_origins has \\['\\*'\\]; give exact origins"):
        ServerConfig(allowed_origins=["*"])
    assert ServerConfig(allowed_origins=["http://localhost:3000"]).allowed_origins == (
        "http://localhost:3000",
    )
