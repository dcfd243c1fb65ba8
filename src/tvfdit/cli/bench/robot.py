"""``tvfdit bench robot``: the leader-follower recorder at 50 Hz on the emulated CobotMagic (four arms,
three cameras): tick period error, slots missed, camera rates and drops (:mod:`tvfdit.robots.bench`)."""

from __future__ import annotations

import argparse
import json
import sys


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "robot", help="recording at 50 Hz on the emulated CobotMagic: tick jitter, camera drops"
    )
    p.add_argument("--seconds", type=float, default=10.0, help="length of the recorded episode")
    p.add_argument("--image-size", type=int, default=224, help="square images stored, px")
    p.add_argument("--camera-fps", type=float, default=30.0, help="the generated cameras' rate")
    p.add_argument("--feedback-timeout-s", type=float, default=None,
                   help="the driver's feedback watchdog (default: robot.example.toml's, 0.1 s; the "
                        "emulated firmware's own measured stalls are allowed on top, the SDK's are not)")  # fmt: skip
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tvfdit.robots.bench import bench_recording
    from tvfdit.robots.cobotmagic.driver import FeedbackTimeout

    try:
        r = bench_recording(args.seconds, args.image_size, args.camera_fps, args.feedback_timeout_s)
    except FeedbackTimeout as e:
        import os

        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
        print(
            f"tvfdit bench robot: the driver's watchdog fired ({e}); the SDK's reader threads share this "
            f"process with the emulated arms and cameras, and the machine is busy (load {load:.1f} on "
            f"{os.cpu_count()} cores): run it on a quieter machine or with a longer --feedback-timeout-s",
            file=sys.stderr,
        )
        return 1
    from tvfdit.hardware import cpu_name

    r["cpu"] = cpu_name()
    if args.json:
        print(json.dumps(r))
        return 0
    e = r["period_error_ms"]
    print(
        f"recording on the emulated CobotMagic ({r['arms']} arms, {len(r['cameras'])} cameras at "
        f"{r['camera_fps_nominal']:g} fps), {r['seconds']:g} s at {r['rate_hz']:g} Hz, {r['cpu']}, "
        f"feedback watchdog {r['feedback_timeout_s']:g} s"
    )
    print(f"  ticks {r['ticks']}  missed slots {r['missed']}")
    print(f"  tick period error  p50 {e['p50']:.3f}   p99 {e['p99']:.3f}   max {e['max']:.3f} ms")
    a = r["feedback_age_ms"]
    print(f"  feedback age (oldest arm)  p50 {a['p50']:.1f}   p99 {a['p99']:.1f}   max {a['max']:.1f} ms")
    for name, c in r["cameras"].items():
        print(
            f"  camera {name:<12} {c['fps']:5.1f} fps  {c['frames']} frames, dropped {c['dropped']}, "
            f"ticks without a new frame {100 * c['repeated_share']:.0f}%  ({c['state']})"
        )
    print(
        f"  after the episode: staging {r['stage_s']:.1f} s, writing the dataset {r['write_dataset_s']:.1f} s"
    )
    return 0
