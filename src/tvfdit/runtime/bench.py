"""``tvfdit bench runtime``: control-period accuracy at 50 Hz with a fake model of a given latency,
and the policy server's loopback round trip for a 3-camera observation (``tvfdit bench server``, the
round trip under load, is in :mod:`tvfdit.runtime.bench_server`).

The loop drives the stand-in simulator (rendering its cameras every tick) through the real runner,
safety layer and control loop; only the model is fake (it sleeps for its latency, like a GPU call
that releases the GIL). Round-trip overhead = client round trip - the server's own inference time.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import numpy as np


def register_bench(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("runtime", help="control period error at 50 Hz and policy-server round trip")
    p.add_argument("--latency-ms", type=float, default=60.0, help="fake model latency in the loop")
    p.add_argument("--seconds", type=float, default=10.0, help="how long the loop runs")
    p.add_argument("--rate", type=float, default=50.0, help="control rate in Hz")
    p.add_argument("--image-size", type=int, default=224, help="square camera images, px")
    p.add_argument("--round-trips", type=int, default=200, help="server requests timed")
    p.add_argument("--server-latency-ms", type=float, default=0.0, help="fake model latency in the server")
    p.add_argument("--realtime-priority", type=int, default=None, help="SCHED_FIFO priority of the loop")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)
    from tvfdit.runtime import bench_server  # ``tvfdit bench server``: the robot beside flooding clients

    bench_server.register(sub)


def bench_loop(
    latency_s: float, seconds: float, rate_hz: float, image_size: int, realtime_priority: int | None
) -> dict[str, Any]:
    from tvfdit.runtime.async_runner import AsyncPolicyRunner
    from tvfdit.runtime.control_loop import ControlConfig, ControlLoop
    from tvfdit.runtime.fakes import FakeModel
    from tvfdit.runtime.robot import KinematicSimRobot, aloha_description
    from tvfdit.runtime.spec import PolicySpec

    spec = PolicySpec(image_size=(image_size, image_size))
    robot = KinematicSimRobot(aloha_description(image_size=spec.image_size, control_hz=rate_hz))
    model = FakeModel(
        spec, latency_s=latency_s, encode_ticks=False, home=np.array(robot.description.home), rate_hz=rate_hz
    )
    loop = ControlLoop(
        robot, AsyncPolicyRunner(model, spec), config=ControlConfig(realtime_priority=realtime_priority)
    )
    s = loop.run(duration_s=seconds)
    return {
        "rate_hz": rate_hz,
        "model_latency_ms": 1e3 * latency_s,
        "ticks": s.ticks,
        "period_error_ms": s.period_error_ms,
        "lateness_ms": s.lateness_ms,
        "tick_compute_ms": s.compute_ms,
        "overruns": s.overruns,
        "missed_ticks": s.missed_ticks,
        "holds": s.runner.holds,
        "chunks": s.runner.inferences,
        "stale_actions_skipped": s.runner.stale_actions,
        "watchdog_trips": s.safety.watchdog_trips,
        "realtime_priority": realtime_priority,
    }


def bench_server(n: int, image_size: int, latency_s: float) -> dict[str, Any]:
    from tvfdit.client import PolicyClient
    from tvfdit.runtime.fakes import FakeModel
    from tvfdit.runtime.server import PolicyServer, ServerConfig, ServerThread
    from tvfdit.runtime.spec import PolicySpec
    from tvfdit.runtime.wire import pack

    spec = PolicySpec(image_size=(image_size, image_size))
    rng = np.random.default_rng(0)
    obs = {
        "images": {
            c: rng.integers(0, 256, (spec.n_frames, image_size, image_size, 3), dtype=np.uint8)
            for c in spec.cameras
        },
        "prompt": "insert the brush into the tube",
        "tick": 0,
    }
    size = len(pack({"type": "infer", "observation": obs}))
    server = PolicyServer(FakeModel(spec, latency_s=latency_s), spec, ServerConfig(port=0))
    rtt, infer, overhead, server_ms = [], [], [], []
    with ServerThread(server) as running, PolicyClient(running.uri) as client:
        for i in range(n + 10):
            t0 = time.perf_counter()
            reply = client.infer(obs)
            dt = 1e3 * (time.perf_counter() - t0)
            if i >= 10:  # warm-up
                rtt.append(dt)
                infer.append(reply["timing"]["infer_ms"])
                server_ms.append(reply["timing"]["server_ms"])
                overhead.append(dt - reply["timing"]["infer_ms"])

    def pct(x: list[float]) -> dict[str, float]:
        a = np.asarray(x)
        return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}

    return {
        "cameras": len(spec.cameras),
        "frames": spec.n_frames,
        "image_size": image_size,
        "request_bytes": size,
        "round_trips": n,
        "rtt_ms": pct(rtt),
        "server_infer_ms": pct(infer),
        "server_total_ms": pct(server_ms),
        "overhead_ms": pct(overhead),
    }


def _fmt(d: dict[str, float]) -> str:
    return f"p50 {d['p50']:7.3f}   p99 {d['p99']:7.3f}   max {d['max']:7.3f} ms"


def run(args: argparse.Namespace) -> int:
    loop = bench_loop(args.latency_ms / 1e3, args.seconds, args.rate, args.image_size, args.realtime_priority)
    server = bench_server(args.round_trips, args.image_size, args.server_latency_ms / 1e3)
    if args.json:
        print(json.dumps({"loop": loop, "server": server}))
        return 0
    rt = f"SCHED_FIFO {loop['realtime_priority']}" if loop["realtime_priority"] else "normal scheduling"
    print(
        f"control loop: {loop['rate_hz']:g} Hz, fake model {loop['model_latency_ms']:g} ms, {loop['ticks']} ticks, {rt}"
    )
    print(f"  period error   {_fmt(loop['period_error_ms'])}   (target p99 <= 2 ms)")
    print(f"  lateness       {_fmt(loop['lateness_ms'])}")
    print(f"  tick compute   {_fmt(loop['tick_compute_ms'])}")
    print(
        f"  overruns {loop['overruns']}  missed {loop['missed_ticks']}  holds {loop['holds']}  chunks {loop['chunks']}  "
        f"stale actions skipped {loop['stale_actions_skipped']}  watchdog trips {loop['watchdog_trips']}"
    )
    print(
        f"server loopback: {server['cameras']} cameras x {server['frames']} frames x {server['image_size']} px, "
        f"{server['request_bytes'] / 2**20:.2f} MiB per request, {server['round_trips']} round trips"
    )
    print(f"  round trip     {_fmt(server['rtt_ms'])}")
    print(f"  server infer   {_fmt(server['server_infer_ms'])}")
    print(f"  overhead       {_fmt(server['overhead_ms'])}   (round trip - inference; target <= 5 ms)")
    return 0
