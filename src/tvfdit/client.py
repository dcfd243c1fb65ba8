"""Thin client for ``tvfdit serve``: needs only numpy, msgpack and websockets (no torch).

    from tvfdit.client import PolicyClient

    with PolicyClient("ws://127.0.0.1:8000", token=None, priority=True) as client:  # the robot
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
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidStatus, InvalidURI
from websockets.sync.client import connect

from tvfdit.runtime.spec import PolicySpec
from tvfdit.runtime.wire import pack, unpack

# websockets >= 15 routes through HTTP(S)_PROXY by default; a robot talking to its policy must not.
_NO_PROXY = {"proxy": None} if "proxy" in inspect.signature(connect).parameters else {}


class ServerError(RuntimeError):
    """The server refused or failed a request; the message is the server's explanation.

    ``code``: the server's error kind where it gave one: ``bad_request`` (this client's fault),
    ``inference_failed`` / ``internal`` (the server's), ``overloaded`` / ``refused`` (not admitted).
    """

    def __init__(self, message: str, code: str | None = None) -> None:
        super().__init__(message)
        self.code = code


PROTOCOL = 2  # the oldest server protocol this client speaks (request ids echoed in replies)
RTC_PROTOCOL = 3  # the first that reads previous_actions and delay (real-time chunking)
PRIORITY_HEADER = "X-Tvfdit-Priority"


def _closed(uri: str, exc: ConnectionClosed) -> str:
    rcvd = exc.rcvd
    return f"connection to {uri} closed ({f'code {rcvd.code}: {rcvd.reason}' if rcvd else 'no close frame'})"


class PolicyClient:
    """A websocket connection to a policy server. Thread-safe: one request at a time.

    ``priority=True`` claims the server's reserved robot slot: this connection's requests go before
    every other client's (``priority_token``: the server's secret for it, if it has one). Each request
    carries an id; a reply whose id is not the current request's (the late answer to a request that
    timed out) is discarded and counted in ``late_replies``.
    """

    def __init__(
        self,
        uri: str = "ws://127.0.0.1:8000",
        token: str | None = None,
        open_timeout_s: float = 10.0,
        timeout_s: float | None = 60.0,
        priority: bool = False,
        priority_token: str | None = None,
    ) -> None:
        self.uri, self.timeout_s = uri, timeout_s
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        if priority or priority_token:
            headers[PRIORITY_HEADER] = priority_token or "1"
        self._stack = contextlib.ExitStack()  # enter the connection the way websockets >= 17 asks
        try:
            connection = connect(
                uri,
                additional_headers=headers or None,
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
        except InvalidURI as exc:
            raise ServerError(f"{uri!r} is not a websocket URI; give one like ws://127.0.0.1:8000") from exc
        except (OSError, InvalidHandshake) as exc:  # refused, unknown host, timed out, not a websocket
            raise ServerError(
                f"no policy server answers at {uri} ({type(exc).__name__}: {exc}); start one there with "
                "`tvfdit serve --checkpoint DIR --port PORT`, or give the URI of a running one"
            ) from exc
        self._lock = threading.Lock()
        self._next_id = 0
        self.late_replies = 0
        self.metadata: dict[str, Any] = self._first_message()
        self.spec = PolicySpec.from_dict(self.metadata)
        self.max_message_bytes = int(self.metadata["max_message_bytes"])
        self.priority = bool(self.metadata.get("priority", False))

    def _first_message(self) -> dict[str, Any]:
        """The server's metadata, or :class:`ServerError` if it did not admit this connection."""
        try:
            first = unpack(self._ws.recv(self.timeout_s))
        except ConnectionClosed as exc:
            self.close()
            raise ServerError(f"{self.uri} refused the connection: {_closed(self.uri, exc)}") from exc
        if isinstance(first, dict) and first.get("type") == "error":
            self.close()
            code = first.get("code")
            raise ServerError(f"{self.uri} refused the connection: {code}: {first.get('error')}", code)
        if not isinstance(first, dict) or first.get("type") != "metadata":
            self.close()
            raise ServerError(f"{self.uri} did not start with metadata; is it a tvfdit policy server?")
        if int(first.get("protocol", 0)) < PROTOCOL:
            self.close()
            raise ServerError(
                f"{self.uri} speaks protocol {first.get('protocol')}, this client needs {PROTOCOL} (replies "
                "matched to requests by id); update tvfdit on the server"
            )
        return first

    def request(self, message: dict[str, Any], check_size: bool = True) -> dict[str, Any]:
        """Send one request and return its reply; raises :class:`ServerError` for an error reply."""
        with self._lock:
            self._next_id += 1
            rid = self._next_id
            payload = pack({**message, "id": rid})
            if check_size and len(payload) > self.max_message_bytes:
                raise ServerError(
                    f"message of {len(payload)} bytes exceeds the server's limit of {self.max_message_bytes}; "
                    "send fewer/smaller images or start the server with a larger --max-message-mb"
                )
            try:
                self._ws.send(payload)
                reply = self._reply_to(rid)
            except ConnectionClosed as exc:
                raise ServerError(_closed(self.uri, exc)) from exc
            except TimeoutError as exc:
                raise ServerError(f"no reply from {self.uri} within {self.timeout_s} s", "timeout") from exc
        if reply.get("type") == "error":
            code = reply.get("code")
            raise ServerError(f"{code or 'error'}: {reply.get('error')}", code)
        return reply

    def _reply_to(self, rid: int) -> dict[str, Any]:
        """The reply with id ``rid``; replies to earlier requests (they timed out) are dropped."""
        deadline = None if self.timeout_s is None else time.monotonic() + self.timeout_s
        while True:
            left = None if deadline is None else max(deadline - time.monotonic(), 0.0)
            reply = unpack(self._ws.recv(left))
            if isinstance(reply, dict) and reply.get("id") == rid:
                return reply
            self.late_replies += 1

    def infer(self, observation: dict[str, Any]) -> dict[str, Any]:
        """``{"actions": float32 (H, A), "tick", "timing": {decode_ms, queue_ms, infer_ms, server_ms}}``."""
        return self.request({"type": "infer", "observation": observation})

    def infer_chunk(self, model_input: dict[str, Any]) -> np.ndarray:
        """The ``infer`` function for :class:`~tvfdit.runtime.async_runner.AsyncPolicyRunner`: (H, A)."""
        return self.infer(model_input)["actions"]

    def ping(self) -> dict[str, Any]:
        return self.request({"type": "ping"})

    def runner(self, prompt: str = "", mode: str = "temporal", m: float = 0.01) -> Any:
        """An :class:`~tvfdit.runtime.async_runner.AsyncPolicyRunner` whose model is this server
        (``mode="rtc"`` needs a server of protocol 3, which reads the real-time-chunking fields)."""
        from tvfdit.runtime.async_runner import AsyncPolicyRunner, RunnerConfig
        from tvfdit.runtime.ensemble import EnsembleConfig

        self.check_rtc(mode)
        config = RunnerConfig(ensemble=EnsembleConfig(mode=mode, m=m), prompt=prompt)
        return AsyncPolicyRunner(self.infer_chunk, self.spec, config)

    def check_rtc(self, mode: str) -> None:
        """:class:`ServerError` for ``mode="rtc"`` against a server older than protocol 3: it would
        ignore the previous chunk and answer unguided chunks."""
        if mode == "rtc" and int(self.metadata.get("protocol", 0)) < RTC_PROTOCOL:
            raise ServerError(
                f"{self.uri} speaks protocol {self.metadata.get('protocol')}; ensemble 'rtc' needs protocol "
                f"{RTC_PROTOCOL} (it sends the previous chunk's actions): update tvfdit on the server or "
                "use ensemble 'temporal'"
            )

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
