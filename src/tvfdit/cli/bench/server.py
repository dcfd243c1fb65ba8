"""``tvfdit bench server``: the robot client's round trip while other clients flood the policy server
(:mod:`tvfdit.runtime.bench_server`)."""

from __future__ import annotations

import argparse
import json
from typing import Any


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
    import numpy as np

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


def run(args: argparse.Namespace) -> int:
    from tvfdit.runtime.bench_server import bench

    counts = [int(x) for x in str(args.flooders).split(",") if x.strip()]
    if any(n < 0 for n in counts) or args.seconds <= 0 or args.rate <= 0:
        raise SystemExit("--flooders takes counts >= 0, e.g. 0,10,40; --seconds and --rate must be > 0")
    infer, spec, what = _policy(args.policy, args.service_ms / 1e3, args.image_size)
    report = bench(
        infer, spec, counts, args.seconds, args.rate, args.watchdog_s, args.max_connections,
        priority=not args.no_priority, what=what,
    )  # fmt: skip
    if args.json:
        print(json.dumps(report))
        return 0
    setup, runs = report, report["runs"]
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
