"""``tvfdit bench server``: the robot client's round trip while other clients flood the policy server.

One robot client asks for a chunk at 50 Hz (one request per control period, its watchdog as the
request timeout) beside N flooding clients that each send the next request as soon as the last is
answered. Everything runs on 127.0.0.1: the server and the robot in this process, the flooders in a
child process (threads), so they do not share this process's interpreter lock. The policy is a fake
that sleeps a fixed service time (like a GPU call that releases the GIL), or the ``tiny`` TVF-DiT
with random weights.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import threading
import time
from collections import Counter
from typing import Any

import numpy as np


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "server", help="policy-server round trip of a 50 Hz robot client beside flooding clients"
    )
    p.add_argument("--flooders", default="0,10,40", help="numbers of flooding clients, one run each")
    p.add_argument("--seconds", type=float, default=10.0, help="how long each run lasts")
    p.add_argument("--rate", type=float, default=50.0, help="the robot client's requests per second")
    p.add_argument("--watchdog-s", type=float, default=0.5, help="the robot's watchdog (its request timeout)")
    p.add_argument("--policy", choices=("fake", "tiny"), default="fake",
                   help="fake: sleeps --service-ms per request; tiny: the tiny TVF-DiT, random weights (torch)")  # fmt: skip
    p.add_argument("--service-ms", type=float, default=15.0, help="the fake policy's time per request")
    p.add_argument("--image-size", type=int, default=224, help="the fake policy's square images, px")
    p.add_argument("--max-connections", type=int, default=None, help="the server's cap (default: its own)")
    p.add_argument("--no-priority", action="store_true",
                   help="the robot connects as an ordinary client, before the flooders")  # fmt: skip
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def _policy(name: str, service_s: float, image_size: int) -> tuple[Any, Any, str]:
    """``(infer, spec, description)`` of the policy served."""
    from tvfdit.runtime.spec import PolicySpec

    if name == "fake":
        from tvfdit.runtime.fakes import FakeModel

        spec = PolicySpec(image_size=(image_size, image_size))
        return FakeModel(spec, latency_s=service_s), spec, f"fake policy, {1e3 * service_s:g} ms per request"
    from tvfdit.config import get_preset
    from tvfdit.models.inference import InferenceEngine, InferenceOptions
    from tvfdit.models.policy import TVFDiTPolicy
    from tvfdit.runtime.policy_io import PolicyInference, set_model_threads
    from tvfdit.runtime.robot import aloha_description

    policy = TVFDiTPolicy(get_preset("tiny", weights="random"))
    d = aloha_description()
    policy.set_normalization({"min": np.asarray(d.joint_low), "max": np.asarray(d.joint_high)})
    set_model_threads()
    infer = PolicyInference(InferenceEngine(policy, InferenceOptions()), seed=0)
    infer.warm_up("insert the brush into the tube")
    return infer, infer.spec, "tiny TVF-DiT, random weights"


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


def bench_one(infer: Any, spec: Any, n: int, args: argparse.Namespace) -> dict[str, Any]:
    from tvfdit.runtime.server import PolicyServer, ServerConfig, ServerThread

    cap = {} if args.max_connections is None else {"max_connections": args.max_connections}
    server = PolicyServer(infer, spec, ServerConfig(host="127.0.0.1", port=0, **cap))
    priority = not args.no_priority
    flood_tally: dict[str, int] = {}
    with ServerThread(server) as running:
        ctx = multiprocessing.get_context("spawn")
        stop, results = ctx.Event(), ctx.Queue()
        child = ctx.Process(target=flood, args=(running.uri, n, spec.to_dict(), stop, results), daemon=True)
        if not priority:  # an ordinary robot client has to get its slot before the flooders
            out = _robot_after(lambda: _start(child, results, n), running.uri, spec, args, priority)
        else:
            _start(child, results, n)
            out = robot(running.uri, spec, args.seconds, args.rate, args.watchdog_s, priority)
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


def _robot_after(start: Any, uri: str, spec: Any, args: argparse.Namespace, priority: bool) -> dict[str, Any]:
    """The robot loop in a thread that connects first, then ``start()`` (the flooders) here."""
    out: dict[str, Any] = {}
    t = threading.Thread(
        target=lambda: out.update(robot(uri, spec, args.seconds, args.rate, args.watchdog_s, priority))
    )
    t.start()
    time.sleep(0.3)  # connected by now
    start()
    t.join()
    return out


def run(args: argparse.Namespace) -> int:
    from tvfdit.runtime.spec import request_bytes

    counts = [int(x) for x in str(args.flooders).split(",") if x.strip()]
    if any(n < 0 for n in counts) or args.seconds <= 0 or args.rate <= 0:
        raise SystemExit("--flooders takes counts >= 0, e.g. 0,10,40; --seconds and --rate must be > 0")
    infer, spec, what = _policy(args.policy, args.service_ms / 1e3, args.image_size)
    runs = [bench_one(infer, spec, n, args) for n in counts]
    setup = {
        "policy": what,
        "cameras": len(spec.cameras),
        "frames": spec.n_frames,
        "image_size": list(spec.image_size),
        "request_mib": round(request_bytes(spec) / 2**20, 3),
        "rate_hz": args.rate,
        "watchdog_s": args.watchdog_s,
        "seconds": args.seconds,
    }
    if args.json:
        print(json.dumps({**setup, "runs": runs}))
        return 0
    print(
        f"policy server on 127.0.0.1: {what}; {setup['cameras']} cameras x {setup['frames']} frames x "
        f"{spec.image_size[0]} px ({setup['request_mib']:.2f} MiB per request); robot client at {args.rate:g} Hz "
        f"({'ordinary' if args.no_priority else 'priority'} connection), watchdog {args.watchdog_s:g} s, "
        f"{args.seconds:g} s per run"
    )
    print("flooders  connected  refused  flood req/s | robot p50      p99      max ms  over watchdog  errors")
    for r in runs:
        rob, fl = r["robot"], r["flood"]
        t = rob["rtt_ms"]
        print(
            f"{r['flooders']:8d}  {fl.get('connected', 0):9d}  {r['server']['refused']:7d}  "
            f"{fl.get('requests', 0) / args.seconds:11.1f} | {t['p50']:9.2f}  {t['p99']:7.2f}  {t['max']:7.2f}"
            f"  {rob['over_watchdog']:13d}  {sum(rob['errors'].values()):6d}"
        )
    return 0
