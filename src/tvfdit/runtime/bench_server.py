"""The robot client's round trip while other clients flood the policy server.

One robot client asks for a chunk at 50 Hz (one request per control period, its watchdog as the
request timeout) beside N flooding clients that each send the next request as soon as the last is
answered. Everything runs on 127.0.0.1: the server and the robot in this process, the flooders in a
child process (threads), so they do not share this process's interpreter lock. The policy is a fake
that sleeps a fixed service time (like a GPU call that releases the GIL), or the ``tiny`` TVF-DiT
with random weights (``tvfdit bench server`` builds it and prints the report).
"""

from __future__ import annotations

import multiprocessing
import threading
import time
from collections import Counter
from typing import Any

import numpy as np


def observation(spec: Any, seed: int = 0) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    h, w = spec.image_size
    images = {c: rng.integers(0, 256, (spec.n_frames, h, w, 3), dtype=np.uint8) for c in spec.cameras}
    obs: dict[str, Any] = {"images": images, "prompt": "insert the brush into the tube", "tick": 0}
    if spec.state_dim:
        obs["state"] = np.zeros(spec.state_dim, np.float32)
    return obs


def flood(uri: str, n: int, spec_dict: dict[str, Any], stop: Any, results: Any) -> None:
    """In a child process: ``n`` clients sending requests back to back until ``stop`` is set."""
    from tvfdit.client import PolicyClient, ServerError
    from tvfdit.runtime.spec import PolicySpec

    obs = observation(PolicySpec.from_dict(spec_dict), seed=1)
    tally: Counter[str] = Counter()
    lock, connected = threading.Lock(), threading.Barrier(n + 1)

    def one() -> None:
        try:
            client = PolicyClient(uri, timeout_s=30.0)
        except ServerError:
            with lock:
                tally["refused"] += 1
            connected.wait()
            return
        with lock:
            tally["connected"] += 1
        connected.wait()
        with client:
            while not stop.is_set():
                try:
                    client.infer(obs)
                    with lock:
                        tally["requests"] += 1
                except ServerError as exc:
                    with lock:
                        tally[f"error_{exc.code}"] += 1
                    if exc.code in (None, "timeout"):
                        break  # the connection is gone or stuck

    threads = [threading.Thread(target=one, daemon=True) for _ in range(n)]
    for t in threads:
        t.start()
    connected.wait()
    results.put("ready")
    for t in threads:
        t.join(60.0)
    results.put(dict(tally))


def robot(
    uri: str, spec: Any, seconds: float, rate: float, watchdog_s: float, priority: bool
) -> dict[str, Any]:
    """One client at ``rate`` Hz; a request that outlasts the watchdog counts as a timeout."""
    from tvfdit.client import PolicyClient, ServerError

    obs, rtt, errors = observation(spec), [], Counter()
    period = 1.0 / rate
    with PolicyClient(uri, timeout_s=watchdog_s, priority=priority) as client:
        granted = client.priority
        t_next = time.perf_counter()
        t_end = t_next + seconds
        k = 0
        while t_next < t_end:
            obs["tick"] = k
            t0 = time.perf_counter()
            try:
                client.infer(obs)
            except ServerError as exc:
                errors[exc.code or "closed"] += 1
            rtt.append(1e3 * (time.perf_counter() - t0))
            k += 1
            t_next += period
            now = time.perf_counter()
            if t_next > now:
                time.sleep(t_next - now)
            else:
                t_next = now  # a late reply: no burst of catch-up requests
        late = client.late_replies
    a = np.asarray(rtt)
    return {
        "requests": len(rtt),
        "priority": granted,
        "rtt_ms": {
            "p50": float(np.percentile(a, 50)),
            "p99": float(np.percentile(a, 99)),
            "max": float(a.max()),
        },
        "over_watchdog": int((a >= 1e3 * watchdog_s).sum()),
        "errors": dict(errors),
        "late_replies_discarded": late,
    }


def bench(
    infer: Any, spec: Any, counts: list[int], seconds: float = 10.0, rate: float = 50.0,
    watchdog_s: float = 0.5, max_connections: int | None = None, priority: bool = True, what: str = "",
) -> dict[str, Any]:  # fmt: skip
    """The report of ``tvfdit bench server``: the set-up and one run per number of flooders in
    ``counts`` (``what``: the policy served, in words)."""
    from tvfdit.runtime.spec import request_bytes

    runs = [bench_one(infer, spec, n, seconds, rate, watchdog_s, max_connections, priority) for n in counts]
    setup = {
        "policy": what,
        "cameras": len(spec.cameras),
        "frames": spec.n_frames,
        "image_size": list(spec.image_size),
        "request_mib": round(request_bytes(spec) / 2**20, 3),
        "rate_hz": rate,
        "watchdog_s": watchdog_s,
        "seconds": seconds,
    }
    return {**setup, "runs": runs}


def bench_one(
    infer: Any, spec: Any, n: int, seconds: float, rate: float, watchdog_s: float,
    max_connections: int | None = None, priority: bool = True,
) -> dict[str, Any]:  # fmt: skip
    """One run: the robot client beside ``n`` flooding clients."""
    from tvfdit.runtime.server import PolicyServer, ServerConfig, ServerThread

    cap = {} if max_connections is None else {"max_connections": max_connections}
    server = PolicyServer(infer, spec, ServerConfig(host="127.0.0.1", port=0, **cap))
    flood_tally: dict[str, int] = {}
    with ServerThread(server) as running:
        ctx = multiprocessing.get_context("spawn")
        stop, results = ctx.Event(), ctx.Queue()
        child = ctx.Process(target=flood, args=(running.uri, n, spec.to_dict(), stop, results), daemon=True)
        if not priority:  # an ordinary robot client has to get its slot before the flooders
            out = _robot_after(lambda: _start(child, results, n), lambda: robot(
                running.uri, spec, seconds, rate, watchdog_s, priority
            ))  # fmt: skip
        else:
            _start(child, results, n)
            out = robot(running.uri, spec, seconds, rate, watchdog_s, priority)
        stop.set()
        if n:
            flood_tally = results.get(timeout=90.0)
            child.join(30.0)
        if child.is_alive():
            child.terminate()
        health = server.health()
    return {
        "flooders": n,
        "robot": out,
        "flood": flood_tally,
        "server": {k: health[k] for k in ("requests", "errors", "connections", "refused")},
    }


def _start(child: Any, results: Any, n: int) -> None:
    if n:
        child.start()
        if results.get(timeout=120.0) != "ready":
            raise RuntimeError("the flooding clients did not start")


def _robot_after(start: Any, robot_loop: Any) -> dict[str, Any]:
    """``robot_loop()`` in a thread that connects first, then ``start()`` (the flooders) here."""
    out: dict[str, Any] = {}
    t = threading.Thread(target=lambda: out.update(robot_loop()))
    t.start()
    time.sleep(0.3)  # connected by now
    start()
    t.join()
    return out
