"""Policy server: a websocket endpoint for a robot stack in another process or machine.

Protocol (every message is msgpack from :mod:`tvfdit.runtime.wire`, binary frames):

- on connect the server sends ``{"type": "metadata", cameras, n_frames, frame_stride, image_size,
  action_dim, chunk_size, state_dim, control_hz, max_message_bytes, protocol, version}``;
- request ``{"type": "infer", "observation": <model input, see tvfdit.runtime.spec>, "id"?: any}``
  -> ``{"type": "actions", "actions": float32 (H, A), "tick", "id", "timing": {...}}``;
- ``{"type": "ping"}`` -> ``{"type": "pong"}``; ``{"type": "metadata"}`` -> the metadata again;
- anything wrong -> ``{"type": "error", "error": "<what and how to fix it>", "timing": {...}}``,
  and the connection stays open. Every reply carries ``timing`` (server-side, milliseconds).

``GET /healthz`` answers JSON over plain HTTP (no token needed, no policy details). With a token,
the websocket handshake needs ``Authorization: Bearer <token>``, else HTTP 401. A message over
``max_message_bytes`` is refused by the websocket layer without buffering it: the connection is
closed with code 1009 and a reason, and the server goes on serving. The policy runs in one worker
thread, so the event loop keeps answering health checks and pings while a model call runs.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import hmac
import json
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from tvfdit.runtime.async_runner import InferFn
from tvfdit.runtime.spec import ObservationError, PolicySpec, validate_model_input
from tvfdit.runtime.wire import WireError, pack, unpack

PROTOCOL_VERSION = 1


@dataclass(frozen=True)
class ServerConfig:
    """``host`` 127.0.0.1 unless you mean to expose the policy (then also set a ``token``); ``port``
    0 picks a free one."""

    host: str = "127.0.0.1"
    port: int = 8000
    token: str | None = None
    max_message_bytes: int = 16 * 2**20
    control_hz: float = 50.0

    def __post_init__(self) -> None:
        if not 0 <= self.port <= 65535:
            raise ValueError(f"ServerConfig.port={self.port} must be in 0..65535 (0 = any free port)")
        if self.token is not None and not self.token:
            raise ValueError("ServerConfig.token is empty; pass None for no token or a non-empty secret")
        if self.max_message_bytes < 1024:
            raise ValueError(
                f"ServerConfig.max_message_bytes={self.max_message_bytes} is below 1 KiB; observations will not fit"
            )
        if not self.control_hz > 0:
            raise ValueError(f"ServerConfig.control_hz={self.control_hz} must be > 0")


def _ms(t0: float, t1: float) -> float:
    return round(1e3 * (t1 - t0), 4)


class PolicyServer:
    """Serves ``infer(model_input) -> (H, A)`` for a policy described by ``spec``."""

    def __init__(
        self, infer: InferFn, spec: PolicySpec, config: ServerConfig | None = None, **metadata: Any
    ) -> None:
        from tvfdit import __version__

        self.infer, self.spec, self.config = infer, spec, config or ServerConfig()
        self._metadata = {
            "type": "metadata",
            "protocol": PROTOCOL_VERSION,
            "version": __version__,
            **spec.to_dict(),
            "control_hz": self.config.control_hz,
            "max_message_bytes": self.config.max_message_bytes,
            **metadata,
        }
        self._executor = concurrent.futures.ThreadPoolExecutor(
            max_workers=1, thread_name_prefix="tvfdit-serve"
        )
        self._counts = {"requests": 0, "errors": 0, "connections": 0}
        self._started = time.monotonic()

    @property
    def metadata(self) -> dict[str, Any]:
        return dict(self._metadata)

    # ---- HTTP side: health and token ------------------------------------------------------

    def _process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        if request.path.split("?", 1)[0] == "/healthz":
            body = {"status": "ok", "uptime_s": round(time.monotonic() - self._started, 3), **self._counts}
            response = connection.respond(200, json.dumps(body) + "\n")
            response.headers["Content-Type"] = "application/json"
            return response
        token = self.config.token
        if token is not None:
            got = request.headers.get("Authorization", "")
            if not hmac.compare_digest(got.encode(), f"Bearer {token}".encode()):
                return connection.respond(
                    401, "missing or wrong token: send the header 'Authorization: Bearer <token>'\n"
                )
        return None

    # ---- websocket side -------------------------------------------------------------------

    async def _handler(self, ws: ServerConnection) -> None:
        self._counts["connections"] += 1
        try:
            await ws.send(pack(self._metadata))
            async for message in ws:
                reply = await self._reply(message)
                await ws.send(pack(reply))
        except ConnectionClosed:
            pass  # the client left, or sent more than max_message_bytes (closed with code 1009)

    def _run_infer(self, obs: dict[str, Any]) -> tuple[np.ndarray, float, float]:
        t0 = time.perf_counter()
        actions = self.infer(obs)
        return actions, t0, time.perf_counter()

    async def _reply(self, message: str | bytes) -> dict[str, Any]:
        t_recv = time.perf_counter()
        self._counts["requests"] += 1
        timing: dict[str, float] = {}
        try:
            if isinstance(message, str):
                raise WireError("text frame received; send binary msgpack frames (see tvfdit.runtime.wire)")
            msg = unpack(message)
            timing["decode_ms"] = _ms(t_recv, time.perf_counter())
            if not isinstance(msg, dict) or "type" not in msg:
                raise WireError("a request must be a map with a 'type': 'infer', 'ping' or 'metadata'")
            kind = msg["type"]
            if kind == "ping":
                reply: dict[str, Any] = {"type": "pong"}
            elif kind == "metadata":
                reply = dict(self._metadata)
            elif kind == "infer":
                obs = validate_model_input(msg.get("observation"), self.spec)
                t_q = time.perf_counter()
                loop = asyncio.get_running_loop()
                actions, t0, t1 = await loop.run_in_executor(self._executor, self._run_infer, obs)
                timing["queue_ms"], timing["infer_ms"] = _ms(t_q, t0), _ms(t0, t1)
                actions = np.asarray(actions, dtype=np.float32)
                if actions.shape != (self.spec.chunk_size, self.spec.action_dim):
                    raise RuntimeError(
                        f"policy returned {actions.shape}, expected (H, A) = ({self.spec.chunk_size}, {self.spec.action_dim})"
                    )
                reply = {"type": "actions", "actions": actions, "tick": obs.get("tick"), "id": msg.get("id")}
            else:
                raise WireError(f"unknown request type {kind!r}; use 'infer', 'ping' or 'metadata'")
        except (WireError, ObservationError) as exc:
            self._counts["errors"] += 1
            reply = {"type": "error", "code": "bad_request", "error": str(exc)}
        except Exception as exc:  # the model failed on this request; keep serving the next one
            self._counts["errors"] += 1
            reply = {"type": "error", "code": "inference_failed", "error": f"{type(exc).__name__}: {exc}"}
        timing["server_ms"] = _ms(t_recv, time.perf_counter())
        reply["timing"] = timing
        return reply

    def _serve(self) -> Any:
        c = self.config
        return serve(
            self._handler,
            c.host,
            c.port,
            process_request=self._process_request,
            max_size=c.max_message_bytes,
            compression=None,  # images do not compress; deflate would only add latency
        )

    async def serve_async(self, stop: asyncio.Event, ready: threading.Event | None = None) -> None:
        """Serve until ``stop`` is set; ``self.port`` is the bound port once ``ready`` is set."""
        async with self._serve() as server:
            self._server: Server = server
            self.port = server.sockets[0].getsockname()[1]
            if ready is not None:
                ready.set()
            await stop.wait()
        self._executor.shutdown(wait=False, cancel_futures=True)

    def serve_forever(self) -> None:
        """Serve in this thread until interrupted (Ctrl-C)."""

        async def main() -> None:
            await self.serve_async(asyncio.Event())

        with contextlib.suppress(KeyboardInterrupt):
            asyncio.run(main())


class ServerThread:
    """Runs a :class:`PolicyServer` in a background thread: ``with ServerThread(server) as s: s.uri``."""

    def __init__(self, server: PolicyServer, start_timeout_s: float = 10.0) -> None:
        self.server, self.start_timeout_s = server, start_timeout_s
        self._ready = threading.Event()
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._error: BaseException | None = None

    @property
    def uri(self) -> str:
        return f"ws://{self.server.config.host}:{self.server.port}"

    @property
    def health_url(self) -> str:
        return f"http://{self.server.config.host}:{self.server.port}/healthz"

    def _run(self) -> None:
        async def main() -> None:
            self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
            await self.server.serve_async(self._stop, self._ready)

        try:
            asyncio.run(main())
        except BaseException as exc:
            self._error = exc
            self._ready.set()

    def start(self) -> ServerThread:
        self._thread = threading.Thread(target=self._run, name="tvfdit-server", daemon=True)
        self._thread.start()
        if not self._ready.wait(self.start_timeout_s):
            raise TimeoutError(f"policy server did not start within {self.start_timeout_s} s")
        if self._error is not None:
            raise RuntimeError(f"policy server failed to start: {self._error!r}") from self._error
        return self

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None and not self._loop.is_closed():
            self._loop.call_soon_threadsafe(self._stop.set)
        if self._thread is not None:
            self._thread.join(10.0)
            self._thread = None

    def __enter__(self) -> ServerThread:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
