"""Leader-follower recording at 50 Hz straight into a LeRobotDataset v3 (``tvfdit record``).

A :class:`TeleopSource` is a robot whose followers follow its leaders: the CobotMagic
(:mod:`tvfdit.robots.cobotmagic`), or the simulator with a scripted leader
(:mod:`tvfdit.robots.sim_teleop`). Every tick, on deadlines ``t0 + k / fps`` (drift-free, as
:mod:`tvfdit.runtime.control_loop` schedules; a tick that ends after the next deadline skips the slots
it missed and counts them), the recorder

1. ``observe()``: the followers' measured joints -> ``observation.state``, the cameras' newest frames
   -> ``observation.images.cam_high`` / ``cam_left_wrist`` / ``cam_right_wrist``;
2. ``teleop_step()``: reads the leaders, commands the followers to them, returns the leaders' joints
   -> ``action`` (as the CobotMagic's own collection does).

The followers follow the leaders all the time; ticks are recorded only while an episode runs. Keys
drive the episodes (:mod:`tvfdit.robots.record_ui`).

Whole or nothing (:mod:`tvfdit.robots.staging`): a kept episode goes at once (in a background
thread, the loop keeps ticking) to the staging folder ``<dataset>.staging/`` as one ``.npz``, written
atomically (temporary file + rename).
When the run ends, for whatever reason short of the process being killed, the dataset is (re)built
from every staged episode; a killed run's episodes are built in by the next run. When a fault ends
it (an exception from the source: an arm's watchdog, a camera), the episode in progress is staged
too, as far as it was recorded, its timing marked ``interrupted`` with the fault; a quit (``q``,
``e``, the e-stop) discards it, as the keys say. The loop starts with ``gc.freeze()``: what is
alive then (pyarrow and the rest, ~200k objects) stays out of the collector's passes, one of which
took 50-250 ms on a loaded 2-core machine, more than the arms' 0.1 s watchdog. The LeRobotDataset
writer cannot append to an encoded dataset, so the staging folder stays as the dataset's source: a
rerun with the same ``--dataset`` records more episodes and rebuilds the dataset with the old ones
first. (Settings that must agree between runs, in ``manifest.json``: fps, image size, cameras,
joints, robot.) Delete the staging folder once the dataset is final.
"""

from __future__ import annotations

import gc
import itertools
import json
import shutil
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from tvfdit.config import ConfigError
from tvfdit.robots.record_ui import CameraLine, Display, KeyReader, Phase, Session, format_status
from tvfdit.robots.staging import holds_episodes, manifest, open_staging, stage_episode, write_dataset
from tvfdit.runtime.control_loop import sleep_until
from tvfdit.runtime.robot import RobotDescription


@runtime_checkable
class TeleopSource(Protocol):
    """A robot whose followers follow its leaders. ``observe()`` as :class:`tvfdit.runtime.robot.Robot`'s
    (followers' ``qpos`` (A,) and ``images`` {policy camera: uint8 (H, W, 3)}; None: nothing new);
    ``teleop_step()`` reads the leaders, commands the followers and returns the leaders' joints (A,)."""

    description: RobotDescription

    def observe(self) -> dict[str, Any] | None: ...

    def teleop_step(self) -> np.ndarray: ...

    def reset(self, seed: int | None = None) -> None: ...

    def stop(self) -> None: ...


@dataclass(frozen=True)
class RecorderConfig:
    """``episodes`` to keep in this run into ``dataset``; ``task`` is the text every episode stores
    (its prompt). ``max_episode_s``: an episode stops by itself after this long (None: only by key;
    required with ``auto``). ``auto``: no keys, every episode starts at once, stops at the cap and is
    kept. ``seed``: episode ``i`` of the dataset resets the source with ``seed + i``. ``realtime``:
    sleep to the tick deadlines (False: tick as fast as the source allows, for a simulator).
    ``reset_episodes``: ``source.reset(seed + i)`` at each episode's start (the sim: a new scene; off for
    the CobotMagic, whose reset homes the followers away from where the leaders hold them)."""

    dataset: Path
    task: str
    episodes: int
    max_episode_s: float | None = None
    auto: bool = False
    seed: int = 0
    realtime: bool = True
    display: bool = True
    reset_episodes: bool = True
    spin_s: float = 0.0003

    def __post_init__(self) -> None:
        object.__setattr__(self, "dataset", Path(self.dataset))
        if self.episodes < 1:
            raise ConfigError(f"RecorderConfig.episodes={self.episodes} must be >= 1")
        if not self.task.strip():
            raise ConfigError("RecorderConfig.task is empty; pass the task's prompt (--task 'pick up ...')")
        if self.max_episode_s is not None and not self.max_episode_s > 0:
            raise ConfigError(f"RecorderConfig.max_episode_s={self.max_episode_s} must be > 0 seconds")
        if self.auto and self.max_episode_s is None:
            raise ConfigError("RecorderConfig: auto mode (--no-keys) needs an episode length (max_episode_s)")

    @property
    def staging(self) -> Path:
        return self.dataset.with_name(self.dataset.name + ".staging")


@dataclass
class EpisodeTiming:
    """One episode's timing: ticks recorded, slots missed, period error p50 / p99 (ms)."""

    index: int
    ticks: int
    missed: int
    period_error_p50_ms: float
    period_error_p99_ms: float
    repeated_frames: dict[str, int]  # ticks whose camera frame was the previous tick's (not new)
    interrupted: str | None = None  # the fault that ended the session during this episode


@dataclass
class RecordSummary:
    """What a run did: episodes kept / discarded in it, all episodes now in the dataset, the tick period
    errors (s) of every recorded tick and the cameras' last status."""

    dataset: Path
    kept: list[int] = field(default_factory=list)
    discarded: int = 0
    total_episodes: int = 0
    period_errors_s: list[float] = field(default_factory=list)
    missed: int = 0
    ticks: int = 0
    episodes: list[EpisodeTiming] = field(default_factory=list)
    cameras: list[Any] = field(default_factory=list)
    stage_s: float = 0.0  # staging the kept episodes (background threads, summed)
    interrupted: int | None = None  # the episode a fault cut short, kept (in ``kept`` too)
    write_s: float = 0.0  # building the dataset from the staged episodes at the end


# ---------------------------------------------------------------------------------- recording


class _Episode:
    """The ticks of the episode being recorded (in memory until kept)."""

    def __init__(self, index: int, cameras: tuple[str, ...], image_size: tuple[int, int]) -> None:
        self.index, self.image_size = index, tuple(image_size)
        self.images: dict[str, list[np.ndarray]] = {c: [] for c in cameras}
        self.state: list[np.ndarray] = []
        self.action: list[np.ndarray] = []
        self.t: list[float] = []
        self.period_error: list[float] = []
        self.missed = 0
        self.interrupted: str | None = None  # why the session ended in this episode (a fault)

    def __len__(self) -> int:
        return len(self.action)

    def add(self, obs: dict[str, Any], action: np.ndarray, t: float, period_error: float) -> None:
        for c, frames in self.images.items():
            img = obs["images"].get(c)
            if img is None:
                raise KeyError(f"the observation lacks camera {c!r}; it has {sorted(obs['images'])}")
            if img.shape != (*self.image_size, 3) or img.dtype != np.uint8:
                raise ValueError(
                    f"camera {c!r} gave a {img.dtype} {img.shape} frame; the recording takes uint8 "
                    f"({self.image_size[0]}, {self.image_size[1]}, 3), the robot description's image_size"
                )
            frames.append(img)
        self.state.append(np.asarray(obs["qpos"], dtype=np.float32))
        self.action.append(np.asarray(action, dtype=np.float32))
        self.t.append(t)
        self.period_error.append(period_error)

    def timing(self) -> EpisodeTiming:
        from tvfdit.robots.record_ui import percentiles_ms

        p50, p99 = percentiles_ms(self.period_error[1:])
        # a camera hands out the same array again when it has no new frame (latest-frame semantics)
        repeated = {c: sum(a is b for a, b in itertools.pairwise(v)) for c, v in self.images.items()}
        return EpisodeTiming(self.index, len(self), self.missed, p50, p99, repeated, self.interrupted)

    def arrays(self, task: str) -> dict[str, np.ndarray | list[np.ndarray]]:
        """What :func:`stage_episode` writes; the images stay lists of frames (stacked as written)."""
        out: dict[str, np.ndarray | list[np.ndarray]] = {f"image.{c}": v for c, v in self.images.items()}
        out["state"], out["action"] = np.stack(self.state), np.stack(self.action)
        out["t"] = np.asarray(self.t, dtype=np.float64)
        out["period_error"] = np.asarray(self.period_error, dtype=np.float64)
        out["task"] = np.asarray(task)
        out["timing"] = np.asarray(json.dumps(self.timing().__dict__))
        return out


@dataclass
class _RunState:
    """What a session's loop carries from tick to tick."""

    next_index: int  # the dataset index of the next episode
    summary: RecordSummary
    writers: list[threading.Thread]  # staging threads
    errors: list[BaseException]  # their failures
    episode: _Episode | None = None
    episode_start: float = 0.0


class Recorder:
    """Runs one recording session of ``source`` (see the module's docstring). ``keys``: a function
    returning the keys typed since its last call (default: the terminal, unless ``config.auto``);
    ``cameras``: a :class:`tvfdit.robots.cameras.CameraSet` whose rates the display shows;
    ``on_tick(k, phase)``: a hook after each tick (tests, benchmarks); ``estop``: what the ``e`` key
    calls (the robot's emergency stop), before the session ends. :meth:`request_stop` (from any
    thread, e.g. a SIGINT handler's worker) ends the session as ``q`` does."""

    def __init__(
        self,
        source: TeleopSource,
        config: RecorderConfig,
        *,
        keys: Callable[[], list[str]] | None = None,
        cameras: Any | None = None,
        on_tick: Callable[[int, Phase], None] | None = None,
        display: Display | None = None,
        estop: Callable[[], None] | None = None,
    ) -> None:
        self.source, self.config = source, config
        self.estop = estop
        self._stop_requested = threading.Event()
        self.description = source.description
        self.fps = float(self.description.control_hz)
        self.keys, self.cameras, self.on_tick = keys, cameras, on_tick
        self.display = display if display is not None else (Display() if config.display else None)
        self.summary: RecordSummary | None = None  # also there when run() raised
        self.cap_ticks = None if config.max_episode_s is None else round(config.max_episode_s * self.fps)
        if self.fps != round(self.fps):
            raise ConfigError(
                f"the robot's control rate {self.fps} Hz must be whole (a dataset's fps is an int)"
            )

    def request_stop(self) -> None:
        """End the session at the next tick, as ``q`` does (thread-safe)."""
        self._stop_requested.set()

    def run(self) -> RecordSummary:
        c, d = self.config, self.description
        staged = open_staging(c.dataset, c.staging, manifest(d, self.fps))
        summary = self.summary = RecordSummary(c.dataset)
        session = Session(c.episodes, auto=c.auto)
        next_index = staged[-1] + 1 if staged else 0
        writers: list[threading.Thread] = []
        errors: list[BaseException] = []
        run = _RunState(next_index, summary, writers, errors)
        reader = None
        try:
            if self.keys is None and not c.auto:
                reader = KeyReader().__enter__()
                self.keys = reader.poll
            self._loop(session, run)
        except Exception as exc:  # a fault (an arm, a camera): what was recorded is kept
            self._keep_interrupted(session, run, exc)
            raise
        finally:
            summary.discarded = session.discarded
            if reader is not None:
                reader.__exit__(None, None, None)
            try:
                self.source.stop()
            finally:
                for t in writers:
                    t.join()
                t0 = time.perf_counter()
                summary.total_episodes = write_dataset(c.dataset, c.staging, d, round(self.fps))
                summary.write_s = time.perf_counter() - t0
                if summary.total_episodes == 0 and not holds_episodes(c.staging):
                    shutil.rmtree(c.staging, ignore_errors=True)
        if errors:
            raise RuntimeError(f"staging an episode failed: {errors[0]}") from errors[0]
        return summary

    def _loop(self, session: Session, run: _RunState) -> None:
        c, period, summary = self.config, 1.0 / self.fps, run.summary
        gc.freeze()  # what is alive now stays out of the collector's passes (module docstring)
        recent: deque[float] = deque(maxlen=int(2 * self.fps))  # the last 2 s of period errors
        starts: deque[float] = deque(maxlen=int(self.fps))  # the last second's tick starts
        t0 = time.perf_counter()
        k, last_start = 0, None
        while session.phase is not Phase.DONE:
            if c.realtime:
                self._sleep_until(t0 + k * period)  # drift-free: never from the previous tick's time
            start = time.perf_counter()
            error = 0.0 if last_start is None else (start - last_start) - period
            last_start = start
            starts.append(start)
            if k > 0:
                recent.append(error)
            self._apply(self._actions(session), session, run)
            if session.phase is Phase.DONE:
                break
            self._tick(session, run, start, error)
            if self.on_tick is not None:
                self.on_tick(k, session.phase)
            if self.display is not None and self.display.due(start):
                rate = (len(starts) - 1) / (starts[-1] - starts[0]) if len(starts) > 1 else 0.0
                self._show(session, run.episode, run.next_index, start - run.episode_start, recent, rate)
            k += 1
            if c.realtime:
                behind = int((time.perf_counter() - t0) / period)
                if behind > k:  # finished after later deadlines: those slots are gone
                    if run.episode is not None and session.phase is Phase.RECORDING:
                        run.episode.missed += self._missed_in_episode(run.episode, behind - k)
                    summary.missed += behind - k
                    k = behind
            else:
                t0 = time.perf_counter() - k * period
        if self.cameras is not None:
            summary.cameras = self.cameras.status()

    def _keep_interrupted(self, session: Session, run: _RunState, exc: Exception) -> None:
        """A fault ended the session: stage the episode in progress (or stopped, not yet reviewed) as it
        is, marked ``interrupted`` with the fault, before the dataset is built."""
        episode = run.episode
        if episode is None or len(episode) == 0 or session.phase not in (Phase.RECORDING, Phase.REVIEW):
            return
        episode.interrupted = f"{type(exc).__name__}: {exc}"
        run.summary.interrupted = episode.index
        self._stage(run)

    def _missed_in_episode(self, ep: _Episode, slots: int) -> int:
        """Of ``slots`` missed slots, those inside the episode (its cap ends it at a slot count)."""
        if self.cap_ticks is None:
            return slots
        return min(slots, max(self.cap_ticks - len(ep) - ep.missed - 1, 0))  # - 1: the next tick's slot

    def _actions(self, session: Session) -> list[str]:
        """This tick's actions: auto mode's, the keys typed since the last tick, a requested stop."""
        actions = session.poll()
        for key in self.keys() if self.keys is not None else ():
            actions += session.key(key)
        if self._stop_requested.is_set():
            actions += session.key("q")
        return actions

    def _apply(self, actions: list[str], session: Session, run: _RunState) -> None:
        for a in actions:
            if a == "start":
                if self.config.reset_episodes:
                    self.source.reset(self.config.seed + run.next_index)
                run.episode = _Episode(run.next_index, self.description.cameras, self.description.image_size)
                run.episode_start = time.perf_counter()
            elif a == "keep" and run.episode is not None:
                self._keep(run)
            elif a == "estop":
                if self.estop is None:
                    self._message("this robot has no emergency stop: quitting")
                else:
                    self.estop()
                    self._message("emergency stop: the robot holds; the session ends")
            elif a == "discard":
                run.episode = None
                self._message(f"episode discarded ({session.discarded} so far)")

    def _tick(self, session: Session, run: _RunState, start: float, error: float) -> None:
        """Observe, teleoperate, and record the tick if an episode is running (stop it at the cap)."""
        obs = self.source.observe()
        action = self.source.teleop_step()
        ep = run.episode
        if session.phase is not Phase.RECORDING or ep is None:
            return
        if obs is None:
            ep.missed += 1
        else:
            ep.add(obs, action, start - run.episode_start, error)
            run.summary.period_errors_s.append(error)
            run.summary.ticks += 1
        if self.cap_ticks is not None and len(ep) + ep.missed >= self.cap_ticks:
            self._apply(session.at_cap(), session, run)

    def _keep(self, run: _RunState) -> None:
        """Stage the running episode in a background thread (the loop keeps ticking)."""
        episode = run.episode
        assert episode is not None
        if len(episode) == 0:
            run.episode = None
            self._message("episode has no ticks: nothing kept")
            return
        timing = self._stage(run)
        self._message(
            f"episode {episode.index} kept: {len(episode)} ticks ({len(episode) / self.fps:.1f} s), "
            f"missed {episode.missed}, period error p50 {timing.period_error_p50_ms:.2f} "
            f"p99 {timing.period_error_p99_ms:.2f} ms"
        )

    def _stage(self, run: _RunState) -> EpisodeTiming:
        """Count the running episode as kept and stage it in a background thread (joined before the
        dataset is built); its timing."""
        episode, summary = run.episode, run.summary
        assert episode is not None
        run.episode = None
        run.next_index += 1
        arrays = episode.arrays(self.config.task)
        timing = episode.timing()
        summary.kept.append(episode.index)
        summary.episodes.append(timing)

        def stage() -> None:
            t0 = time.perf_counter()
            try:
                stage_episode(self.config.staging, episode.index, arrays)
            except BaseException as e:  # reported when the run ends
                run.errors.append(e)
            summary.stage_s += time.perf_counter() - t0

        t = threading.Thread(target=stage, name=f"stage-episode-{episode.index}")
        t.start()
        run.writers.append(t)
        return timing

    def _message(self, text: str) -> None:
        if self.display is not None:
            self.display.message(text)

    def _show(self, session: Session, episode: _Episode | None, next_index: int, seconds: float,
              recent: deque[float], rate: float) -> None:  # fmt: skip
        cams = []
        if self.cameras is not None:
            cams = [CameraLine(s.policy_name, s.fps, s.dropped, s.state) for s in self.cameras.status()]
        n = episode.index if episode is not None else next_index
        secs = max(seconds, 0.0) if session.phase is Phase.RECORDING else 0.0
        lines = format_status(
            session.phase, n, session.kept, session.wanted, secs, rate, list(recent),
            episode.missed if episode is not None else 0, cams, keys=not self.config.auto,
        )  # fmt: skip
        self.display.show(lines, time.perf_counter())

    def _sleep_until(self, deadline: float) -> None:
        sleep_until(deadline, self.config.spin_s)
