"""Control-period accuracy at 50 Hz with a fake model of a given latency,
and the policy server's loopback round trip for a 3-camera observation (``tvfdit bench server``, the
round trip under load, is in :mod:`tvfdit.runtime.bench_server`); ``tvfdit bench runtime`` prints them.

The loop drives the stand-in simulator (rendering its cameras every tick) through the real runner,
safety layer and control loop; only the model is fake (it sleeps for its latency, like a GPU call
that releases the GIL). Round-trip overhead = client round trip - the server's own inference time.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np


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
