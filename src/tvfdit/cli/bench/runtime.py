"""``tvfdit bench runtime``: control-period accuracy at 50 Hz with a fake model of a given latency,
and the policy server's loopback round trip (:mod:`tvfdit.runtime.bench`)."""

from __future__ import annotations

import argparse
import json


def register(sub: argparse._SubParsersAction) -> None:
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


def _fmt(d: dict[str, float]) -> str:
    return f"p50 {d['p50']:7.3f}   p99 {d['p99']:7.3f}   max {d['max']:7.3f} ms"


def run(args: argparse.Namespace) -> int:
    from tvfdit.runtime.bench import bench_loop, bench_server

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
