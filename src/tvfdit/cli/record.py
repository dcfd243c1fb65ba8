"""``tvfdit record``: leader-follower demonstrations at 50 Hz into a LeRobotDataset v3
(:mod:`tvfdit.robots.recorder`; keys in :mod:`tvfdit.robots.record_ui`).

``--robot sim``: the ALOHA sim with the task's scripted expert as the leader (``--task`` is a sim
task; episodes are the task's length, seeds ``--seed + i``). ``--robot cobotmagic``: the real arms and
cameras of ``--config robot.toml``. ``--robot cobotmagic-emulated``: the same driver on emulated
Pipers and generated cameras (no hardware; ``--config``'s ports, home and calibration, never its cameras).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

ROBOTS = ("sim", "cobotmagic", "cobotmagic-emulated")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "record",
        help="record leader-follower demonstrations into a LeRobotDataset v3",
        description="Keys (a foot pedal that types them works the same): space starts an episode and stops "
        "it, k keeps it, d discards it, q quits, e or Esc is the emergency stop (then quits). Kept episodes "
        "are written whole; a rerun with the same --dataset appends. Guide: docs/cobotmagic.md.",
    )
    p.add_argument("--robot", choices=ROBOTS, required=True,
                   help="sim: the ALOHA sim with a scripted leader; cobotmagic: the real robot (--config); "
                        "cobotmagic-emulated: emulated Pipers and generated cameras")  # fmt: skip
    p.add_argument("--task", required=True,
                   help="the task's prompt, stored with every episode (--robot sim: a sim task, e.g. "
                        "transfer_cube, whose concise prompt is stored)")  # fmt: skip
    p.add_argument(
        "--episodes", type=int, required=True, help="episodes to keep in this run (a rerun appends)"
    )
    p.add_argument(
        "--dataset", type=Path, required=True, help="the dataset directory (created or appended to)"
    )
    p.add_argument("--config", type=Path, default=None,
                   help="robot.toml (--robot cobotmagic; optional for cobotmagic-emulated)")  # fmt: skip
    p.add_argument("--no-keys", action="store_true",
                   help="no keyboard: every episode starts at once, stops at --episode-seconds and is kept")  # fmt: skip
    p.add_argument("--episode-seconds", type=float, default=None,
                   help="an episode stops by itself after this long (default: --robot sim the task's "
                        "length; else only by key)")  # fmt: skip
    p.add_argument("--seed", type=int, default=0, help="--robot sim: episode i of the dataset uses seed + i")
    p.add_argument("--image-size", type=int, default=224, help="square images, px (the policy's size)")
    p.add_argument("--realtime", action="store_true",
                   help="--robot sim: tick on the 50 Hz deadlines (default: as fast as the sim runs)")  # fmt: skip
    p.add_argument("--no-display", action="store_true", help="no status display on stderr")
    p.set_defaults(func=record_command)


def _sim_source(args: argparse.Namespace) -> tuple[Any, str, float, None]:
    from tvfdit.robots.sim_teleop import SimTeleop
    from tvfdit.sim import prompts
    from tvfdit.sim.names import TASKS

    if args.task not in TASKS:
        from tvfdit.config import ConfigError, did_you_mean

        raise ConfigError(
            f"--robot sim --task {args.task!r} is not a sim task {list(TASKS)}.{did_you_mean(args.task, TASKS)}"
        )
    source = SimTeleop(args.task, image_size=args.image_size)
    prompt = prompts.episode_task(args.task, args.seed)
    return source, prompt, source.episode_ticks / source.description.control_hz, None


def _cobotmagic_source(args: argparse.Namespace) -> tuple[Any, str, float | None, Any]:
    from tvfdit.config import ConfigError
    from tvfdit.robots.cameras import CameraSet, generated_tables

    try:
        from tvfdit.robots.cobotmagic import driver
        from tvfdit.robots.cobotmagic.config import EXAMPLE, load_config
    except ImportError as e:
        if (e.name or "").startswith("tvfdit"):
            why = "this tvfdit has no CobotMagic driver (tvfdit.robots.cobotmagic); update tvfdit"
        else:
            why = f"the driver needs {e.name!r}: pip install 'tvfdit[cobotmagic]'"
        raise ConfigError(f"--robot {args.robot}: {why} ({e})") from e
    emulated = args.robot == "cobotmagic-emulated"
    if args.config is None and not emulated:
        raise ConfigError(
            f"--robot cobotmagic needs --config robot.toml (start from {EXAMPLE.name} in the package)"
        )
    config = load_config(args.config if args.config is not None else EXAMPLE)
    if emulated:  # three test patterns at the policy's size, as run's emulated robot: never --config's
        tables = generated_tables(width=args.image_size, height=args.image_size)
        if args.config is not None and config.cameras:
            print(f"note: --robot cobotmagic-emulated records generated cameras; the [cameras] of {args.config} "
                  "are not opened (record with --robot cobotmagic to use them)", file=sys.stderr)  # fmt: skip
    elif config.cameras:
        tables = config.cameras
    else:
        raise ConfigError(
            f"{args.config} has no [cameras.<name>] tables; add one per camera (see {EXAMPLE.name})"
        )
    if not emulated:  # all four ports (the leaders too: they are recorded) before the cameras start
        from tvfdit.robots.cobotmagic.config import ARMS

        try:
            for arm in ARMS:
                driver.check_can_port(config.can[arm])
        except driver.CobotMagicError as e:
            raise ConfigError(str(e)) from e
    cameras = CameraSet.from_config(tables, (args.image_size, args.image_size)).start()
    try:
        cameras.wait_ready()
        cls = driver.CobotMagic
        robot = cls.emulated(config, cameras=cameras) if emulated else cls.connect(config, cameras=cameras)
    except driver.CobotMagicError as e:  # a CAN port down, an arm that does not enable: the fix is named
        cameras.close()
        raise ConfigError(str(e)) from e
    except ImportError as e:  # piper_sdk or python-can, imported when the arms are opened
        cameras.close()
        raise ConfigError(
            f"--robot {args.robot} needs {e.name!r}: pip install 'tvfdit[cobotmagic]' ({e})"
        ) from e
    except BaseException:
        cameras.close()
        raise
    return robot, args.task, args.episode_seconds, cameras


def _kept(recorder: Any, config: Any) -> str:
    s = recorder.summary
    n = s.total_episodes if s is not None else 0
    if s is not None and s.interrupted is not None:  # a fault: the episode in progress is kept too
        return (f"{config.dataset} holds the {n} episodes kept, with episode {s.interrupted} as far as it "
                "was recorded (marked \"interrupted\" in meta/info.json; a rerun appends)")  # fmt: skip
    return f"{config.dataset} holds the {n} episodes kept (not the one in progress, if any; a rerun appends)"


def record_command(args: argparse.Namespace) -> int:
    from tvfdit.config import ConfigError
    from tvfdit.data.errors import UnsafeOutputError
    from tvfdit.robots.record_ui import percentiles_ms
    from tvfdit.robots.recorder import Recorder, RecorderConfig

    make = _sim_source if args.robot == "sim" else _cobotmagic_source
    source, prompt, default_s, cameras = make(args)
    try:
        seconds = args.episode_seconds if args.episode_seconds is not None else default_s
        try:
            config = RecorderConfig(
                dataset=args.dataset, task=prompt, episodes=args.episodes, max_episode_s=seconds,
                auto=args.no_keys, seed=args.seed, realtime=args.robot != "sim" or args.realtime,
                display=not args.no_display, reset_episodes=args.robot == "sim",
            )  # fmt: skip
        except ValueError as err:
            raise ConfigError(str(err)) from err
        hardware = args.robot != "sim"
        estopped = False
        recorder = Recorder(source, config, cameras=cameras, estop=source.estop if hardware else None)
        try:
            if hardware:  # Ctrl-C: the e-stop (the followers hold), then the session ends
                from tvfdit.robots.cobotmagic.estop import EStopTrigger

                with EStopTrigger(source.estop, on_estop=recorder.request_stop, keys=False) as trigger:
                    summary = recorder.run()
                estopped = trigger.reason is not None
                if estopped:
                    print(f"emergency stop ({trigger.reason}): the arms hold their position", file=sys.stderr)
            else:
                summary = recorder.run()
        except (FileExistsError, UnsafeOutputError) as err:
            raise ConfigError(str(err)) from err
        except KeyboardInterrupt:
            print(f"\ninterrupted; {_kept(recorder, config)}", file=sys.stderr)
            return 130
        except Exception as err:  # a camera, an arm or the bus failed: what was kept is written; say so
            print(f"\nthe recording stopped; {_kept(recorder, config)}", file=sys.stderr)
            if hardware:  # an arm's fault (feedback stopped, an arm disabled) is one line, as in run
                from tvfdit.robots.cobotmagic.driver import CobotMagicError, EStopActive

                if isinstance(err, CobotMagicError):
                    print(f"error: {type(err).__name__}: {err}", file=sys.stderr)
                    return 130 if isinstance(err, EStopActive) else 1  # the e-stop landed mid-tick
            raise
    finally:
        source.close()  # the CobotMagic's closes its cameras too
    p50, p99 = percentiles_ms(summary.period_errors_s)
    timing = (
        f"tick period error p50 {p50:.2f} p99 {p99:.2f} ms, {summary.missed} slots missed"
        if config.realtime
        else "not paced (sim)"
    )
    print(
        f"kept {len(summary.kept)} episodes (discarded {summary.discarded}); {config.dataset} now holds "
        f"{summary.total_episodes} episodes; {timing}"
    )
    return 130 if estopped else 0  # as tvfdit run: an e-stop ends the command with 130
