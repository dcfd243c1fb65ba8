"""Thin client for ``tvfdit serve``: needs only numpy, msgpack and websockets (no torch).

    from tvfdit.client import PolicyClient

    with PolicyClient("ws://127.0.0.1:8000", token=None) as client:
        print(client.metadata)                       # cameras, image size, chunk length, ...
        reply = client.infer(model_input)            # {"actions": (H, A), "timing": {...}}
        runner = client.runner(prompt="insert the peg")  # same async semantics as in-process
        with runner:
            runner.observe(k, robot_observation)     # every tick
            result = runner.action(k)                # never waits for the server

``model_input`` is ``{"images": {camera: uint8 (T, H, W, 3)}, "prompt": str, "state"?: (S,)}``;
the runner builds it from per-tick robot observations. See :mod:`tvfdit.runtime.server`.
"""

from __future__ import annotations

import contextlib
import inspect
import json
import threading
import time
import urllib.request
from typing import Any

import numpy as np
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from tvfdit.runtime.spec import PolicySpec
from tvfdit.runtime.wire import pack, unpack

# websockets >= 15 routes through HTTP(S)_PROXY by default; a robot talking to its policy must not.
_NO_PROXY = {"proxy": None} if "proxy" in inspect.signature(connect).parameters else {}


class ServerError(RuntimeError):
    """The server refused or failed a request; the message is the server's explanation."""


class PolicyClient:
    """A websocket connection to a policy server. Thread-safe: one request at a time."""

    def __init__(
        self,
        uri: str = "ws://127.0.0.1:8000",
        token: str | None = None,
        open_timeout_s: float = 10.0,
        timeout_s: float | None = 60.0,
    ) -> None:
        self.uri, self.timeout_s = uri, timeout_s
        headers = {"Authorization": f"Bearer {token}"} if token else None
        self._stack = contextlib.ExitStack()  # enter the connection the way websockets >= 17 asks
        try:
            connection = connect(
                uri,
                additional_headers=headers,
                open_timeout=open_timeout_s,
                compression=None,  # images do not compress; deflate would only add latency
                max_size=None,  # replies are small action chunks from a server we chose
                **_NO_PROXY,
            )
            self._ws = self._stack.enter_context(connection)
        except InvalidStatus as exc:
            body = exc.response.body.decode(errors="replace").strip() if exc.response.body else ""
            raise ServerError(
                f"{uri} refused the connection: HTTP {exc.response.status_code} {body}"
            ) from exc
        self._lock = threading.Lock()
        self.metadata: dict[str, Any] = unpack(self._ws.recv(timeout_s))
        if self.metadata.get("type") != "metadata":
            raise ServerError(f"{uri} did not start with metadata; is it a tvfdit policy server?")
        self.spec = PolicySpec.from_dict(self.metadata)
        self.max_message_bytes = int(self.metadata["max_message_bytes"])

    def request(self, message: dict[str, Any], check_size: bool = True) -> dict[str, Any]:
        """Send one request and return the reply; raises :class:`ServerError` for an error reply."""
        payload = pack(message)
        if check_size and len(payload) > self.max_message_bytes:
            raise ServerError(
                f"message of {len(payload)} bytes exceeds the server's limit of {self.max_message_bytes}; "
                "send fewer/smaller images or start the server with a larger --max-message-mb"
            )
        with self._lock:
            try:
                self._ws.send(payload)
                reply = unpack(self._ws.recv(self.timeout_s))
            except ConnectionClosed as exc:
                rcvd = exc.rcvd
                why = f"code {rcvd.code}: {rcvd.reason}" if rcvd is not None else "no close frame"
                raise ServerError(f"connection to {self.uri} closed ({why})") from exc
            except TimeoutError as exc:
                raise ServerError(f"no reply from {self.uri} within {self.timeout_s} s") from exc
        if reply.get("type") == "error":
            raise ServerError(f"{reply.get('code', 'error')}: {reply.get('error')}")
        return reply

    def infer(self, observation: dict[str, Any]) -> dict[str, Any]:
        """``{"actions": float32 (H, A), "tick", "timing": {decode_ms, queue_ms, infer_ms, server_ms}}``."""
        return self.request({"type": "infer", "observation": observation})

    def infer_chunk(self, model_input: dict[str, Any]) -> np.ndarray:
        """The ``infer`` function for :class:`~tvfdit.runtime.async_runner.AsyncPolicyRunner`: (H, A)."""
        return self.infer(model_input)["actions"]

    def ping(self) -> dict[str, Any]:
        return self.request({"type": "ping"})

    def runner(self, prompt: str = "", mode: str = "temporal", m: float = 0.01) -> Any:
        """An :class:`~tvfdit.runtime.async_runner.AsyncPolicyRunner` whose model is this server."""
        from tvfdit.runtime.async_runner import AsyncPolicyRunner, RunnerConfig
        from tvfdit.runtime.ensemble import EnsembleConfig

        config = RunnerConfig(ensemble=EnsembleConfig(mode=mode, m=m), prompt=prompt)
        return AsyncPolicyRunner(self.infer_chunk, self.spec, config)

    def close(self) -> None:
        self._stack.close()

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def health(url: str = "http://127.0.0.1:8000/healthz", timeout_s: float = 5.0) -> dict[str, Any]:
    """GET the server's health endpoint; raises ``OSError`` if it does not answer."""
    t0 = time.perf_counter()
    opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))  # never route localhost via a proxy
    with opener.open(url, timeout=timeout_s) as response:
        body = json.loads(response.read())
    body["rtt_ms"] = round(1e3 * (time.perf_counter() - t0), 3)
    return body
