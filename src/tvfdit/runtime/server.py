"""Policy server: a websocket endpoint for a robot stack in another process or machine.

Protocol 3 (every message is msgpack from :mod:`tvfdit.runtime.wire`, binary frames):

- on connect the server sends ``{"type": "metadata", cameras, n_frames, frame_stride, image_size,
  action_dim, chunk_size, state_dim, control_hz, max_message_bytes, protocol, version, priority}``
  and what the caller adds (``tvfdit serve``: ``rtc: {"max_guidance"}``);
- request ``{"type": "infer", "observation": <model input, see tvfdit.runtime.spec>, "id"?: int | str}``
  -> ``{"type": "actions", "actions": float32 (H, A), "tick", "id", "timing": {...}}``. Protocol 3 adds
  two optional observation fields for real-time chunking, ``previous_actions`` float32 (R, A) and
  ``delay`` int (ticks): with them the chunk is a guided continuation of the previous one. A
  protocol-2 request has neither and is answered as before;
- ``{"type": "ping"}`` -> ``{"type": "pong"}``; ``{"type": "metadata"}`` -> the metadata again;
- anything wrong -> ``{"type": "error", "code", "error": "<what and how to fix it>", "id", "timing"}``,
  and the connection stays open. ``code`` says whose fault it is: ``bad_request`` (the sender's: a
  malformed message, a wrong shape, a non-finite or absurd state, an input the model refused),
  ``inference_failed`` (the model's: it raised, or returned a wrong shape or non-finite actions, which
  are never sent), ``internal`` (a server bug). Every reply echoes the request's ``id`` (an int or a
  string of at most 128 characters, else ``bad_request``) and carries ``timing`` (server-side, ms).

Admission: ``GET /healthz`` answers JSON over plain HTTP (no token needed, no policy details). A
handshake with an ``Origin`` header (every browser sends one) is refused with HTTP 403 unless the
origin is in ``allowed_origins``: a web page open on the robot's machine cannot drive the policy.
With a token, the handshake needs ``Authorization: Bearer <token>``, else HTTP 401. Beyond
``max_connections`` a connection gets ``{"type": "error", "code": "overloaded"}`` and is closed with
code 1013 (try again later).

Fairness: one model worker (:mod:`tvfdit.runtime.model_worker`) runs one request at a time. A
connection has at most one request in flight (its next message is read after its reply), and waiting
requests are served in arrival order, so no client can queue more than one request ahead of another.
A client that sends the header ``X-Tvfdit-Priority`` (the robot: ``PolicyClient(priority=True)``)
gets one of ``max_priority_connections`` reserved slots, outside ``max_connections``, and its requests
go before all others: it waits for at most the one request the model is running. With a
``priority_token`` the header must carry it (else the connection is refused, code ``refused``).

Buffering is bounded: a message over ``max_message_bytes`` (default: twice a full observation of the
policy) is refused by the websocket layer without buffering it (close code 1009), and a connection
buffers at most one message beyond the one being answered (then TCP pushes back on the sender).
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import json
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response
from websockets.protocol import State

from tvfdit.config import ConfigError
from tvfdit.runtime.async_runner import InferFn
from tvfdit.runtime.model_worker import ModelWorker
from tvfdit.runtime.spec import (
    ActionLimits,
    ObservationError,
    PolicySpec,
    request_bytes,
    validate_model_input,
)
from tvfdit.runtime.wire import WireError, pack, unpack

# 2: request ids echoed, error codes, admission (connection cap, priority, Origin); 3: the optional
# real-time-chunking fields previous_actions and delay (protocol-2 requests are still accepted)
PROTOCOL_VERSION = 3
PRIORITY_HEADER = "X-Tvfdit-Priority"
MAX_ID_CHARS = 128
CLOSE_TRY_AGAIN_LATER, CLOSE_POLICY_VIOLATION = 1013, 1008

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ServerConfig:
    """``host`` 127.0.0.1 unless you mean to expose the policy (then also set a ``token``); ``port``
    0 picks a free one. ``max_message_bytes`` None: twice a full observation of the policy served
    (:func:`tvfdit.runtime.spec.request_bytes`). ``max_connections``: ordinary clients at once;
    ``max_priority_connections``: reserved slots for clients that claim priority (the robot), and
    ``priority_token`` the secret such a claim must carry (None: any client may claim a free slot).
    ``allowed_origins``: browser origins (``"http://localhost:3000"``) allowed to connect; none by
    default. ``action_limits``: the range the actions must lie in (``tvfdit serve``: the robot's joint
    limits, or the checkpoint's action range); outputs beyond it are ``inference_failed`` and
    ``previous_actions`` beyond it ``bad_request``, never a success (None: finite is enough)."""

    host: str = "127.0.0.1"
    port: int = 8000
    token: str | None = None
    max_message_bytes: int | None = None
    control_hz: float = 50.0
    max_connections: int = 8
    max_priority_connections: int = 1
    priority_token: str | None = None
    allowed_origins: tuple[str, ...] = ()
    action_limits: ActionLimits | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "allowed_origins", tuple(self.allowed_origins))
        if not 0 <= self.port <= 65535:
            raise ConfigError(f"ServerConfig.port={self.port} must be in 0..65535 (0 = any free port)")
        for name in ("token", "priority_token"):
            if getattr(self, name) is not None and not getattr(self, name):
                raise ConfigError(
                    f"ServerConfig.{name} is empty; pass None for no {name} or a non-empty secret"
                )
        if self.max_message_bytes is not None and self.max_message_bytes < 1024:
            raise ConfigError(
                f"ServerConfig.max_message_bytes={self.max_message_bytes} is below 1 KiB; observations will "
                "not fit (None sizes it to the policy's observations)"
            )
        if not self.control_hz > 0:
            raise ConfigError(f"ServerConfig.control_hz={self.control_hz} must be > 0")
        if self.max_connections < 1:
            raise ConfigError(f"ServerConfig.max_connections={self.max_connections} must be >= 1")
        if self.max_priority_connections < 0:
            raise ConfigError(
                f"ServerConfig.max_priority_connections={self.max_priority_connections} must be >= 0 "
                "(0: no client may claim priority)"
            )
        bad = [o for o in self.allowed_origins if not isinstance(o, str) or "://" not in o]
        if bad:
            raise ConfigError(
                f"ServerConfig.allowed_origins has {bad}; give exact origins like 'http://localhost:3000'"
            )


class RequestFailed(Exception):
    """A request the server answers with an error of ``code`` (whose fault: see the module doc)."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code


def _ms(t0: float, t1: float) -> float:
    return round(1e3 * (t1 - t0), 4)


def request_id(msg: dict[Any, Any]) -> int | str | None:
    """The request's ``id``, checked before it is echoed: None, an int or a short string."""
    rid = msg.get("id")
    ok = rid is None or (isinstance(rid, int) and not isinstance(rid, bool))
    if not ok and not (isinstance(rid, str) and len(rid) <= MAX_ID_CHARS):
        shown = type(rid).__name__ if not isinstance(rid, str) else f"a string of {len(rid)} characters"
        raise WireError(
            f"request 'id' is {shown}; send an integer or a string of at most {MAX_ID_CHARS} characters"
        )
    return rid


def checked_actions(actions: Any, spec: PolicySpec, limits: ActionLimits | None = None) -> np.ndarray:
    """The model's output as float32 (H, A), all finite and within ``limits`` (if given), or
    :class:`RequestFailed` (``inference_failed``)."""
    try:
        with np.errstate(over="ignore"):
            out = np.asarray(actions, dtype=np.float32)
    except (TypeError, ValueError) as exc:
        raise RequestFailed(
            "inference_failed", f"the policy returned {type(actions).__name__}: {exc}"
        ) from exc
    want = (spec.chunk_size, spec.action_dim)
    if out.shape != want:
        raise RequestFailed(
            "inference_failed", f"the policy returned {out.shape}, expected (H, A) = {want}; check its config"
        )
    bad = ~np.isfinite(out)
    if bad.any():
        row, col = (int(i) for i in np.argwhere(bad)[0])
        raise RequestFailed(
            "inference_failed",
            f"the policy returned {int(bad.sum())} non-finite actions of {out.size} (first at row {row}, "
            f"joint {col}); none were sent. The observation passed the input checks: check the policy's "
            "normalisation statistics and inference dtype",
        )
    problem = None if limits is None else limits.problem(out, "the policy's chunk")
    if problem is not None:
        raise RequestFailed(
            "inference_failed",
            f"{problem}; none were sent. Check that the checkpoint was trained for this robot and its "
            "normalisation statistics",
        )
    return out


class PolicyServer:
    """Serves ``infer(model_input) -> (H, A)`` for a policy described by ``spec``."""

    def __init__(
        self, infer: InferFn, spec: PolicySpec, config: ServerConfig | None = None, **metadata: Any
    ) -> None:
        from tvfdit import __version__

        self.infer, self.spec, self.config = infer, spec, config or ServerConfig()
        limits = self.config.action_limits
        if limits is not None and len(limits.low) != spec.action_dim:
            raise ConfigError(
                f"ServerConfig.action_limits cover {len(limits.low)} joints, the policy outputs "
                f"{spec.action_dim}: serve it with the limits of the robot it was trained for"
            )
        limit = self.config.max_message_bytes
        self.max_message_bytes = 2 * request_bytes(spec) if limit is None else limit
        self._metadata = {
            "type": "metadata",
            "protocol": PROTOCOL_VERSION,
            "version": __version__,
            **spec.to_dict(),
            "control_hz": self.config.control_hz,
            "max_message_bytes": self.max_message_bytes,
            **metadata,
        }
        self._worker = ModelWorker(infer)
        self._active = {True: 0, False: 0}  # open connections: priority, ordinary
        self._counts = {"requests": 0, "errors": 0, "connections": 0, "refused": 0}
        self._started = time.monotonic()

    @property
    def metadata(self) -> dict[str, Any]:
        return dict(self._metadata)

    def health(self) -> dict[str, Any]:
        return {
            "status": "ok",
            "uptime_s": round(time.monotonic() - self._started, 3),
            **self._counts,
            "active": self._active[True] + self._active[False],
            "waiting": self._worker.waiting,
            "busy": self._worker.busy,
        }

    # ---- HTTP side: health, Origin and token ----------------------------------------------

    def _process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        if request.path.split("?", 1)[0] == "/healthz":
            response = connection.respond(200, json.dumps(self.health()) + "\n")
            response.headers["Content-Type"] = "application/json"
            return response
        origin = request.headers.get("Origin")
        if origin is not None and origin not in self.config.allowed_origins:
            self._counts["refused"] += 1
            return connection.respond(
                403,
                f"Origin {origin!r} refused: browser pages may not drive the policy; if this page should, "
                f"start the server with --allow-origin {origin}\n",
            )
        token = self.config.token
        if token is not None:
            got = request.headers.get("Authorization", "")
            if not hmac.compare_digest(got.encode(), f"Bearer {token}".encode()):
                return connection.respond(
                    401, "missing or wrong token: send the header 'Authorization: Bearer <token>'\n"
                )
        return None

    # ---- websocket side -------------------------------------------------------------------

    def _admit(self, ws: ServerConnection) -> tuple[bool, tuple[str, int, str] | None]:
        """``(priority, refusal)``: refusal = (code, close code, message) when the connection may not stay."""
        c = self.config
        claim = ws.request.headers.get(PRIORITY_HEADER) if ws.request is not None else None
        if claim is None:
            if self._active[False] >= c.max_connections:
                return False, (
                    "overloaded", CLOSE_TRY_AGAIN_LATER,
                    f"the server has {c.max_connections} connections already (its max_connections, "
                    "--max-connections); close one or start the server with a higher limit",
                )  # fmt: skip
            return False, None
        if c.priority_token is not None and not hmac.compare_digest(
            claim.encode(), c.priority_token.encode()
        ):
            return True, (
                "refused", CLOSE_POLICY_VIOLATION,
                f"wrong priority token in the {PRIORITY_HEADER} header; pass the server's priority token "
                "(--priority-token-file) or connect without priority",
            )  # fmt: skip
        if self._active[True] >= c.max_priority_connections:
            return True, (
                "refused", CLOSE_TRY_AGAIN_LATER,
                f"the server's {c.max_priority_connections} priority connection(s) are taken (one robot "
                "at a time); close the other robot client or connect without priority",
            )  # fmt: skip
        return True, None

    async def _refuse(self, ws: ServerConnection, code: str, close_code: int, message: str) -> None:
        self._counts["refused"] += 1
        log.info("refused a connection from %s: %s", ws.remote_address, message)
        with contextlib.suppress(ConnectionClosed):
            await ws.send(pack({"type": "error", "code": code, "error": message, "id": None, "timing": {}}))
            await ws.close(close_code, message.split(";")[0][:120])

    async def _handler(self, ws: ServerConnection) -> None:
        priority, refusal = self._admit(ws)
        if refusal is not None:
            await self._refuse(ws, *refusal)
            return
        self._active[priority] += 1
        self._counts["connections"] += 1
        wanted = lambda: ws.state is State.OPEN  # noqa: E731  (skip the request of a client that left)
        try:
            await ws.send(pack({**self._metadata, "priority": priority}))
            async for message in ws:
                reply = await self._reply(message, priority, wanted)
                await ws.send(self._encode(reply))
        except ConnectionClosed:
            pass  # the client left, or sent more than max_message_bytes (closed with code 1009)
        finally:
            self._active[priority] -= 1

    def _encode(self, reply: dict[str, Any]) -> bytes:
        try:
            return pack(reply)
        except WireError as exc:  # every echoed field is checked first, so this is a server bug
            log.exception("cannot encode a reply")
            return pack({"type": "error", "code": "internal", "error": f"cannot encode the reply: {exc}",
                         "id": reply.get("id"), "timing": reply.get("timing", {})})  # fmt: skip

    async def _reply(
        self, message: str | bytes, priority: bool, wanted: Callable[[], bool]
    ) -> dict[str, Any]:
        t_recv = time.perf_counter()
        self._counts["requests"] += 1
        timing: dict[str, float] = {}
        rid = None
        try:
            if isinstance(message, str):
                raise WireError("text frame received; send binary msgpack frames (see tvfdit.runtime.wire)")
            msg = unpack(message)
            timing["decode_ms"] = _ms(t_recv, time.perf_counter())
            if not isinstance(msg, dict) or "type" not in msg:
                raise WireError("a request must be a map with a 'type': 'infer', 'ping' or 'metadata'")
            rid = request_id(msg)
            reply = await self._answer(msg, priority, wanted, timing)
        except (WireError, ObservationError) as exc:  # the sender's fault, the model's input checks included
            reply = {"type": "error", "code": "bad_request", "error": str(exc)}
        except RequestFailed as exc:
            reply = {"type": "error", "code": exc.code, "error": str(exc)}
        except Exception as exc:  # a server bug: answer it and keep serving the next request
            log.exception("request failed inside the server")
            reply = {"type": "error", "code": "internal", "error": f"{type(exc).__name__}: {exc}"}
        if reply["type"] == "error":
            self._counts["errors"] += 1
        reply["id"] = rid
        timing["server_ms"] = _ms(t_recv, time.perf_counter())
        reply["timing"] = timing
        return reply

    async def _answer(
        self, msg: dict[Any, Any], priority: bool, wanted: Callable[[], bool], timing: dict[str, float]
    ) -> dict[str, Any]:
        kind = msg["type"]
        if kind == "ping":
            return {"type": "pong"}
        if kind == "metadata":
            return {**self._metadata, "priority": priority}
        if kind != "infer":
            raise WireError(f"unknown request type {kind!r}; use 'infer', 'ping' or 'metadata'")
        obs = validate_model_input(msg.get("observation"), self.spec)
        limits = self.config.action_limits
        if limits is not None and "previous_actions" in obs:
            problem = limits.problem(obs["previous_actions"], "observation['previous_actions']")
            if problem is not None:
                raise ObservationError(
                    f"{problem}; send the previous chunk's remaining actions as the robot would take them"
                )
        t_q = time.perf_counter()
        try:
            actions, t0, t1 = await self._worker.submit(obs, priority, wanted)
        except ObservationError:
            raise  # the model refused the input (e.g. a prompt a deployment checkpoint does not know)
        except Exception as exc:  # the model failed on this request; keep serving the next one
            raise RequestFailed("inference_failed", f"{type(exc).__name__}: {exc}") from exc
        timing["queue_ms"], timing["infer_ms"] = _ms(t_q, t0), _ms(t0, t1)
        actions = checked_actions(actions, self.spec, limits)
        return {"type": "actions", "actions": actions, "tick": obs.get("tick")}

    def _serve(self) -> Any:
        c = self.config
        return serve(
            self._handler,
            c.host,
            c.port,
            process_request=self._process_request,
            max_size=self.max_message_bytes,
            max_queue=1,  # one message waits beyond the one being answered; then TCP pushes back
            compression=None,  # images do not compress; deflate would only add latency
        )

    async def serve_async(self, stop: asyncio.Event, ready: threading.Event | None = None) -> None:
        """Serve until ``stop`` is set; ``self.port`` is the bound port once ``ready`` is set."""
        self._worker.start()
        try:
            async with self._serve() as server:
                self._server: Server = server
                self.port = server.sockets[0].getsockname()[1]
                if ready is not None:
                    ready.set()
                await stop.wait()
        finally:
            await self._worker.stop()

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
