"""``tvfdit run``: drive a robot with a policy through the 50 Hz runtime loop.

Exit codes: 0 the run went its length (``--seconds``, a replay's end); 1 a fault ended or spoiled
it (the model failed, a CobotMagic fault such as a ``FeedbackTimeout`` while homing, or the watchdog
held the robot for more than ``--max-watchdog-share`` of the ticks, e.g. when an arm's feedback
stopped); 2 a user error
(a bad option, file or config), one line with the fix; 130 the emulated or real CobotMagic's
emergency stop (Ctrl-C, a key). Whatever ends the run, the model's call in flight is waited for
before the process exits (an exit inside a torch call aborts the process: SIGABRT, 134), the robot
is closed and its cameras with it.

Heavy imports (torch, the model, MuJoCo) happen inside the command functions.
"""

from __future__ import annotations

import argparse
import gc
import json
import sys
from pathlib import Path
from typing import Any

from tvfdit.cli.options import DTYPES, add_ensemble_args, add_guidance_arg, add_token_args, secret, token


def _share(text: str) -> float:
    value = float(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"{text} is not a share between 0 and 1")
    return value


def register(sub: argparse._SubParsersAction) -> None:
    run = sub.add_parser("run", help="drive a robot with a policy through the 50 Hz runtime loop")
    src = run.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", type=Path, help="policy checkpoint directory (save_pretrained)")
    src.add_argument("--server", metavar="URI", help="a running 'tvfdit serve', e.g. ws://127.0.0.1:8000")
    src.add_argument(
        "--playback", type=Path, metavar="EPISODE", help="play an episode .npz's actions open-loop"
    )
    run.add_argument(
        "--robot",
        choices=("sim", "aloha", "replay", "cobotmagic", "cobotmagic-emulated"),
        default="sim",
        help="sim: a kinematic stand-in (no physics, synthetic images); aloha: the MuJoCo ALOHA scene "
        "of --task (tvfdit[sim]); replay: a recorded episode; cobotmagic: the CobotMagic's two follower "
        "arms over CAN (tvfdit[cobotmagic], --config robot.toml); cobotmagic-emulated: the same driver "
        "and SDK on four emulated Piper arms and synthetic cameras",
    )
    run.add_argument("--config", type=Path, default=None, metavar="ROBOT_TOML",
                     help="--robot cobotmagic: the robot's ports, home pose, calibration and cameras "
                     "(default for cobotmagic-emulated: the shipped robot.example.toml)")  # fmt: skip
    run.add_argument("--task", default="transfer_cube", help="the --robot aloha scene's task")
    run.add_argument("--fovy", default=None, metavar="CAMERA=DEGREES[,...]",
                     help="--robot aloha: camera fields of view (default: as the checkpoint's data was recorded)")  # fmt: skip
    run.add_argument("--episode", type=Path, help="recorded episode .npz for --robot replay")
    run.add_argument("--prompt", default=None,
                     help="task instruction sent with every observation (default: with --checkpoint, the "
                     "first prompt it was trained or exported with; else none)")  # fmt: skip
    run.add_argument("--seconds", type=float, default=10.0, help="how long to run")
    run.add_argument("--rate", type=float, default=None, help="control rate in Hz (default: the robot's, 50)")
    add_ensemble_args(run)
    add_guidance_arg(run)
    run.add_argument(
        "--device",
        default="auto",
        help="torch device for --checkpoint: auto (default: CUDA when present, else the CPU), cpu, cuda or cuda:N",
    )
    run.add_argument("--threads", type=int, default=None,
                     help="--checkpoint on the CPU: the model's torch threads (default: one fewer than the "
                     "cores, leaving one to the loop)")  # fmt: skip
    run.add_argument("--dtype", default="auto", choices=DTYPES, help="inference dtype")
    run.add_argument("--seed", type=int, default=0, help="seed of the sampling noise and the sim's start")
    run.add_argument("--realtime-priority", type=int, default=None, help="SCHED_FIFO priority of the loop")
    run.add_argument("--max-watchdog-share", type=_share, default=0.1, metavar="SHARE",
                     help="exit with an error (code 1) when the watchdog held more than this share of the "
                     "ticks (default 0.1: a run that mostly held is no success)")  # fmt: skip
    run.add_argument("--json", action="store_true", help="print the stats as one JSON object")
    run.add_argument("--cross-embodiment", action="store_true",
                     help="--checkpoint: run it on a robot other than the one it was trained for, on purpose "
                     "(without it such a run is refused)")  # fmt: skip
    run.add_argument("--priority-token-file", type=Path, default=None,
                     help="--server: the server's priority token, for the robot's priority slot")  # fmt: skip
    add_token_args(run)
    run.set_defaults(func=run_command)


def _make_robot(args: argparse.Namespace, spec: Any) -> Any:
    from tvfdit.runtime.robot import Episode, KinematicSimRobot, ReplayRobot, aloha_description

    if args.robot == "replay":
        if args.episode is None:
            raise SystemExit(
                "tvfdit run --robot replay needs --episode FILE.npz (write one with Episode.save)"
            )
        return ReplayRobot(Episode.load(args.episode))
    if args.robot in ("cobotmagic", "cobotmagic-emulated"):
        return _cobotmagic(args, spec)
    if args.robot == "aloha":
        from tvfdit.sim.aloha import AlohaSim, SimConfig, parse_fovy

        scene: dict[str, Any] = {}  # the scene's fields of view and the default meshes
        if args.checkpoint is not None:
            from tvfdit.eval.evaluate import recorded_scene

            scene = recorded_scene(args.checkpoint)  # as the checkpoint's training data was drawn
        if args.fovy is not None:
            scene["fovy"] = parse_fovy(args.fovy)
        if args.rate not in (None, 50.0):
            raise SystemExit("--robot aloha steps its physics 20 ms per tick: it runs at --rate 50 only")
        cfg = SimConfig(task=args.task, cameras=spec.cameras, image_size=spec.image_size, **scene)
        print(f"robot: AlohaSim ({args.task}, seed {args.seed}, cameras {list(cfg.cameras)} at "
              f"{cfg.image_size}{', fovy ' + str(dict(cfg.fovy)) if cfg.fovy else ''})")  # fmt: skip
        return AlohaSim(cfg, seed=args.seed)
    print("robot: KinematicSimRobot, a stand-in (first-order joints, synthetic images, no physics)")
    desc = aloha_description(cameras=spec.cameras, image_size=spec.image_size, control_hz=args.rate or 50.0)
    robot = KinematicSimRobot(desc)
    robot.reset(seed=args.seed)
    return robot


def _cobotmagic(args: argparse.Namespace, spec: Any) -> Any:
    """The CobotMagic's followers (enabled and homed), or the emulated ones."""
    from tvfdit.config import ConfigError
    from tvfdit.robots.cobotmagic.config import EXAMPLE, load_config
    from tvfdit.robots.cobotmagic.driver import CobotMagic, CobotMagicError, check_can_port

    if args.config is None and args.robot == "cobotmagic":
        raise SystemExit(f"tvfdit run --robot cobotmagic needs --config robot.toml (start from {EXAMPLE})")
    hz = args.rate or 50.0  # the safety layer's max_delta is per tick of this rate
    try:
        config = load_config(args.config or EXAMPLE)
        if args.robot == "cobotmagic-emulated":
            from tvfdit.robots.cobotmagic.emulator import SyntheticCameras, emulated_cobotmagic

            print(
                "robot: CobotMagic on emulated Piper arms (piper_sdk on a virtual CAN bus, synthetic cameras)"
            )
            cameras = SyntheticCameras(spec.cameras, spec.image_size)
            return _home(emulated_cobotmagic(config, cameras, home=False, leaders=False, control_hz=hz))
        for arm in ("left_follower", "right_follower"):  # the CAN ports before the cameras start
            check_can_port(config.can[arm])
        from tvfdit.robots.cameras import CameraSet

        cameras = CameraSet.from_config(config.cameras, image_size=spec.image_size).start()
        print(f"robot: CobotMagic (followers on {config.can['left_follower']}, {config.can['right_follower']}; "
              f"cameras {list(cameras.names)}); e-stop: Ctrl-C or the e key")  # fmt: skip
        try:
            cameras.wait_ready()  # every camera delivers before the arms move
            robot = CobotMagic.connect(config, cameras, leaders=False, home=False, control_hz=hz)
        except BaseException:
            cameras.close()
            raise
        return _home(robot)
    except (ConfigError, CobotMagicError) as exc:
        raise SystemExit(f"error: {exc}") from None


def _home(robot: Any) -> Any:
    """Enable and home the followers, Ctrl-C or the e key stopping it; the robot, or SystemExit
    (the robot closed)."""
    from tvfdit.robots.cobotmagic.driver import EStopActive
    from tvfdit.robots.cobotmagic.estop import EStopTrigger

    try:
        with EStopTrigger(robot.estop):
            robot.reset()
    except BaseException as exc:
        robot.close()
        if isinstance(exc, EStopActive):
            print(_ESTOPPED)
            raise SystemExit(130) from None
        raise
    return robot


def run_command(args: argparse.Namespace) -> int:
    """``tvfdit run``; torch's thread count, changed for the model, is restored on return."""
    threads = None
    if args.checkpoint is not None:
        import torch

        threads = torch.get_num_threads()
    try:
        return _run(args)
    finally:
        if threads is not None:
            torch.set_num_threads(threads)


def _run(args: argparse.Namespace) -> int:
    from tvfdit.runtime.async_runner import PolicyError

    infer, spec, client = _policy(args)
    if args.checkpoint is not None and not _warm_up(infer, args):
        return 1
    gc.freeze()  # the model and the libraries stay out of the collector's passes while homing
    robot = _make_robot(args, spec)
    try:
        _check_embodiment(args, robot.description)
        stats = _drive(robot, infer, _fitted_spec(args, spec, robot.description), args)
    except PolicyError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except _robot_errors() as exc:  # the CobotMagic's e-stop or a hardware fault ends the run
        from tvfdit.robots.cobotmagic.driver import EStopActive

        if isinstance(exc, EStopActive):  # the loop's next command met the latched e-stop
            print(_ESTOPPED)
            return 130
        print(f"error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    finally:
        if client is not None:
            client.close()
        if hasattr(robot, "close"):  # the sim's GL contexts
            robot.close()
    code = _report(stats, _robot_outcome(args, robot), args)
    return 130 if args.robot in ("cobotmagic", "cobotmagic-emulated") and robot.estopped else code


def _check_embodiment(args: argparse.Namespace, description: Any) -> None:
    """--checkpoint: refuse it on a robot it was not trained for, unless --cross-embodiment."""
    if args.checkpoint is None:
        return
    from tvfdit.models.checkpoint_meta import read_checkpoint_meta
    from tvfdit.robots.embodiment import check_robot

    meta = read_checkpoint_meta(args.checkpoint)
    for difference in check_robot(meta, description, allow_cross_embodiment=args.cross_embodiment):
        print(f"cross-embodiment run (--cross-embodiment): {difference}")


def _policy(args: argparse.Namespace) -> tuple[Any, Any, Any]:
    """``(infer, spec, client)`` from ``--checkpoint``, ``--server`` (the client, to close) or
    ``--playback``."""
    if args.checkpoint is not None:
        from tvfdit.runtime.policy_io import load_inference

        infer = load_inference(
            args.checkpoint, args.device, args.seed, args.dtype, max_guidance=args.max_guidance
        )
        if infer.device.type == "cpu" or args.threads is not None:
            from tvfdit.runtime.policy_io import set_model_threads

            n = set_model_threads(args.threads)
            print(
                f"model threads: {n}{' (one core left to the control loop)' if args.threads is None else ''}"
            )
        return infer, infer.spec, None
    if args.server is not None:
        from tvfdit.client import PolicyClient

        client = PolicyClient(  # the robot: its requests go before any other client's
            args.server, token=token(args), priority=True, priority_token=secret(args.priority_token_file)
        )
        client.check_rtc(args.ensemble)  # the guidance clip is the server's (tvfdit serve --max-guidance)
        return client.infer_chunk, client.spec, client
    from tvfdit.runtime.robot import Episode, playback_infer
    from tvfdit.runtime.spec import PolicySpec

    episode = Episode.load(args.playback)
    spec = PolicySpec(n_frames=1, action_dim=episode.actions.shape[1])
    return playback_infer(episode, spec.chunk_size), spec, None


def _warm_up(infer: Any, args: argparse.Namespace) -> bool:
    """Run the checkpoint's model before the robot depends on it (``--prompt`` default: the
    checkpoint's); False, with the error printed, when it cannot run."""
    if args.prompt is None:
        args.prompt = infer.default_prompt()
        print(f"prompt: {args.prompt!r}")
    try:
        print(f"policy warmed up in {infer.warm_up(args.prompt):.1f} s")
    except ValueError as exc:  # an ObservationError: e.g. a prompt a deployment checkpoint does not know
        print(f"error: {exc}", file=sys.stderr)
        return False
    return True


def _fitted_spec(args: argparse.Namespace, spec: Any, d: Any) -> Any:
    """``spec`` checked against the robot's description ``d`` (the playback baseline looks at no image:
    it takes the robot's cameras)."""
    from tvfdit.runtime.spec import PolicySpec

    if args.playback is not None:
        spec = PolicySpec(cameras=d.cameras, n_frames=1, image_size=d.image_size, action_dim=spec.action_dim)
    missing = [c for c in spec.cameras if c not in d.cameras]
    if missing or tuple(d.image_size) != tuple(spec.image_size):
        raise SystemExit(
            f"the robot delivers cameras {list(d.cameras)} at {tuple(d.image_size)}, the policy needs "
            f"{list(spec.cameras)} at {tuple(spec.image_size)}; record the episode with the policy's cameras"
        )
    return spec


_ESTOPPED = "emergency stop: the arms hold their position; a new run resets and homes them"


def _robot_errors() -> tuple[type[BaseException], ...]:
    from tvfdit.robots.cobotmagic.driver import CobotMagicError

    return (CobotMagicError,)


def _drive(robot: Any, infer: Any, spec: Any, args: argparse.Namespace) -> Any:
    """The control loop's stats after ``--seconds`` (a replay: the recording's length)."""
    from tvfdit.runtime.async_runner import AsyncPolicyRunner, RunnerConfig
    from tvfdit.runtime.control_loop import ControlConfig, ControlLoop
    from tvfdit.runtime.ensemble import EnsembleConfig
    from tvfdit.runtime.robot import ReplayRobot

    runner = AsyncPolicyRunner(
        infer, spec, RunnerConfig(EnsembleConfig(args.ensemble, args.m), args.prompt or "")
    )
    config = ControlConfig(rate_hz=args.rate, realtime_priority=args.realtime_priority)
    loop = ControlLoop(robot, runner, config=config)
    max_ticks = len(robot.episode) if isinstance(robot, ReplayRobot) else None
    gc.freeze()  # the loaded model and libraries stay out of the collector's passes: no long pause
    try:
        if args.robot not in ("cobotmagic", "cobotmagic-emulated"):
            return loop.run(max_ticks=max_ticks, duration_s=args.seconds)
        from tvfdit.robots.cobotmagic.estop import EStopTrigger

        with EStopTrigger(robot.estop, on_estop=loop.stop) as trigger:  # Ctrl-C or a key: stop and hold
            stats = loop.run(max_ticks=max_ticks, duration_s=args.seconds)
        if trigger.reason is not None:
            print(_ESTOPPED)
        return stats
    finally:  # the model's call in flight ends before the process does (an exit inside it aborts)
        if runner.busy:
            print("waiting for the model's call in flight to end", file=sys.stderr, flush=True)
        runner.join()


def _robot_outcome(args: argparse.Namespace, robot: Any) -> dict[str, Any]:
    """What the robot says of the run: the sim's reward stage (0-4) and success, a replay's deviation."""
    from tvfdit.runtime.robot import ReplayRobot

    extra: dict[str, Any] = {}
    if args.robot == "aloha":  # the task's reward stage (0-4) and whether it was solved
        extra.update(reward=robot.reward, max_reward=robot.max_reward, success=bool(robot.success))
    if isinstance(robot, ReplayRobot) and robot.commands:
        import numpy as np

        n = len(robot.commands)
        extra["mean_abs_deviation_from_recording"] = float(
            np.abs(np.stack(robot.commands) - robot.episode.actions[:n]).mean()
        )
    return extra


def _report(stats: Any, extra: dict[str, Any], args: argparse.Namespace) -> int:
    """Print the stats; 1 when the watchdog held the robot for more than ``--max-watchdog-share``."""
    if args.json:
        print(json.dumps({"ticks": stats.ticks, "sources": stats.sources, **_timing(stats), **extra}))
    else:
        print(stats.summary())
        for key, value in extra.items():
            shown = f"{value:.4f}" if isinstance(value, float) else str(value)
            print(f"{key.replace('_', ' ')}: {shown}")
    if stats.watchdog_share > args.max_watchdog_share:
        reasons = sorted(
            {e.reason.split(" for ")[0] for e in stats.safety.events if e.kind == "watchdog_trip"}
        )
        print(
            f"error: the watchdog held the robot for {stats.safety.watchdog_ticks} of {stats.ticks} ticks "
            f"({100 * stats.watchdog_share:.0f}% > --max-watchdog-share {args.max_watchdog_share:g}): "
            f"{'; '.join(reasons) or 'see the summary'}. The model or the cameras did not keep up",
            file=sys.stderr,
        )
        return 1
    return 0


def _timing(stats: Any) -> dict[str, Any]:
    return {
        "period_error_ms": stats.period_error_ms,
        "lateness_ms": stats.lateness_ms,
        "overruns": stats.overruns,
        "holds": stats.runner.holds,
        "delay_ticks": stats.runner.delay_ticks,
        "watchdog_trips": stats.safety.watchdog_trips,
        "watchdog_ticks": stats.safety.watchdog_ticks,
        "watchdog_share": stats.watchdog_share,
        "rejected_chunks": stats.runner.rejected_chunks,
        "failed_inferences": stats.runner.failed_inferences,
        "observe_errors": stats.observe_errors,
    }
