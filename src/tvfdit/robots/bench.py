"""The recorder on the emulated CobotMagic: tick timing at 50 Hz and the cameras' drops.

Four emulated Pipers (:mod:`tvfdit.robots.cobotmagic.emulator`: firmware on python-can's virtual
bus, the SDK's own encoding and decoding, feedback at 200 Hz) and three ``generated`` cameras at a USB
camera's rate and size (30 fps, 640 x 480, resized to the policy's 224 x 224), all in this one
process, as ``tvfdit record --robot cobotmagic-emulated`` runs them. One episode of ``seconds`` is
recorded in auto mode into a temporary dataset (staged and encoded, then deleted). Reported: the
tick period error (|interval between tick starts - 20 ms|) p50 / p99 / max, the slots missed, per
camera the measured rate, the frames dropped during the episode (capture gaps of n periods count
n - 1) and the share of ticks that saw no new frame (30 fps cameras at 50 Hz: 0.4 by design), and
the seconds to stage the episode and to encode the dataset after it, and the age of the newest
feedback of the arm that is furthest behind, after each tick (p50 / p99 / max: the margin left to
the driver's watchdog). ``tvfdit bench robot`` prints it.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np


def bench_recording(
    seconds: float = 10.0,
    image_size: int = 224,
    camera_fps: float = 30.0,
    feedback_timeout_s: float | None = None,
) -> dict[str, Any]:
    """``feedback_timeout_s``: the driver's watchdog (None: ``robot.example.toml``'s, 0.1 s); on a busy
    machine the emulated firmware's threads can be starved for longer, which the watchdog reports."""
    import dataclasses

    from tvfdit.robots.cameras import CameraSet, generated_tables
    from tvfdit.robots.cobotmagic.config import EXAMPLE, load_config
    from tvfdit.robots.cobotmagic.driver import CobotMagic
    from tvfdit.robots.record_ui import Phase
    from tvfdit.robots.recorder import Recorder, RecorderConfig

    cams = CameraSet.from_config(generated_tables(camera_fps), (image_size, image_size)).start()
    robot = None
    try:
        cams.wait_ready()
        robot_config = load_config(EXAMPLE)
        if feedback_timeout_s is not None:
            robot_config = dataclasses.replace(robot_config, feedback_timeout_s=feedback_timeout_s)
        robot = CobotMagic.emulated(robot_config, cameras=cams)
        with tempfile.TemporaryDirectory(prefix="tvfdit-bench-robot-") as tmp:
            config = RecorderConfig(
                Path(tmp) / "ds",
                "bench",
                1,
                max_episode_s=seconds,
                auto=True,
                display=False,
                reset_episodes=False,
            )
            before: dict[str, Any] = {}
            after: dict[str, Any] = {}
            ages: list[float] = []

            def on_tick(k: int, phase: Phase) -> None:  # the cameras' counters over the episode's ticks
                if phase is Phase.RECORDING:
                    (after if before else before).update({s.policy_name: s for s in cams.status()})
                    ages.append(time.time() - min(arm.read().stamp for arm in robot.arms.values()))

            summary = Recorder(robot, config, cameras=cams, on_tick=on_tick).run()
    finally:
        if robot is not None:
            robot.close()
        cams.close()
    ep = summary.episodes[0]
    errors = 1e3 * np.abs(np.asarray(summary.period_errors_s[1:]))
    cameras = {
        name: {
            "fps": round(s.fps, 2),
            "frames": s.frames - before[name].frames,
            "dropped": s.dropped - before[name].dropped,
            "repeated_share": round(ep.repeated_frames[name] / ep.ticks, 3),
            "state": s.state,
        }
        for name, s in after.items()
    }
    return {
        "seconds": seconds,
        "rate_hz": 50.0,
        "ticks": ep.ticks,
        "missed": ep.missed,
        "period_error_ms": {
            "p50": float(np.percentile(errors, 50)),
            "p99": float(np.percentile(errors, 99)),
            "max": float(errors.max()),
        },
        "feedback_age_ms": {  # the oldest arm's newest feedback, after each tick
            "p50": 1e3 * float(np.percentile(ages, 50)),
            "p99": 1e3 * float(np.percentile(ages, 99)),
            "max": 1e3 * float(max(ages)),
        },
        "cameras": cameras,
        "camera_fps_nominal": camera_fps,
        "image_size": image_size,
        "arms": 4,
        "feedback_timeout_s": robot_config.feedback_timeout_s,
        "stage_s": round(summary.stage_s, 2),
        "write_dataset_s": round(summary.write_s, 2),
    }
