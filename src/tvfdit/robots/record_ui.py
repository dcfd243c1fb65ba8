"""The recorder's operator interface: keys, the state machine they drive, and the status display.

Keys (case-insensitive; a foot pedal that types these keys works the same):

========  =========================================================================
space     start an episode (idle); stop it (recording) and wait for keep / discard
k         keep the stopped episode (review); while recording: stop and keep at once
d         discard the stopped episode (review); while recording: stop and discard
q         quit: finished (kept) episodes are written; an episode not yet kept is discarded
e, Esc    emergency stop (a robot that has one: the CobotMagic's followers hold where they are),
          then quit as ``q`` does; Ctrl-C does the same on the CobotMagic
========  =========================================================================

Between episodes the followers keep following the leaders (nothing is recorded), so the operator
can put the arms where the next episode starts. An episode that reaches the length cap stops by
itself and waits for review. In auto mode (``--no-keys``) every episode starts at once, stops at the
cap and is kept.
"""

from __future__ import annotations

import os
import select
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import Enum
from typing import TextIO

import numpy as np

KEYS_HELP = "space start/stop · k keep · d discard · q quit · e/Esc e-stop"


class Phase(str, Enum):
    IDLE = "idle"  # teleoperating, not recording: waiting for space
    RECORDING = "recording"
    REVIEW = "review"  # stopped: waiting for k (keep) or d (discard)
    DONE = "done"


@dataclass
class Session:
    """The recorder's state machine. :meth:`key` and :meth:`at_cap` return the actions the recorder
    carries out, in order: ``start``, ``stop``, ``keep``, ``discard``, ``estop``, ``quit``. ``wanted``: episodes
    to keep in this run; ``auto``: start at once, keep at the cap, no keys."""

    wanted: int
    auto: bool = False
    phase: Phase = Phase.IDLE
    kept: int = 0
    discarded: int = 0
    log: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.wanted < 1:
            raise ValueError(f"Session.wanted={self.wanted} must be >= 1 episode")

    def _go(self, phase: Phase, *actions: str) -> list[str]:
        self.phase = phase
        for a in actions:
            if a == "keep":
                self.kept += 1
            elif a == "discard":
                self.discarded += 1
        self.log.extend(actions)
        if "keep" in actions and self.kept >= self.wanted:
            self.phase = Phase.DONE
            self.log.append("done")
            return [*actions, "done"]
        return list(actions)

    def poll(self) -> list[str]:
        """What happens without a key: in auto mode an idle session starts the next episode."""
        if self.auto and self.phase is Phase.IDLE:
            return self._go(Phase.RECORDING, "start")
        return []

    def key(self, k: str) -> list[str]:
        k = k.lower()
        p = self.phase
        if k in ("q", "e", "\x1b") and p is not Phase.DONE:
            unkept = ["discard"] if p in (Phase.RECORDING, Phase.REVIEW) else []
            return self._go(Phase.DONE, *unkept, *(["estop"] if k != "q" else []), "quit")
        if p is Phase.IDLE and k == " ":
            return self._go(Phase.RECORDING, "start")
        if p is Phase.RECORDING:
            if k == " ":
                return self._go(Phase.REVIEW, "stop")
            if k in ("k", "d"):
                return self._go(Phase.IDLE, "stop", "keep" if k == "k" else "discard")
        if p is Phase.REVIEW and k in ("k", "d"):
            return self._go(Phase.IDLE, "keep" if k == "k" else "discard")
        return []  # a key that means nothing now is ignored

    def at_cap(self) -> list[str]:
        """The episode reached its length cap: stop (and, in auto mode, keep)."""
        if self.phase is not Phase.RECORDING:
            return []
        if self.auto:
            return self._go(Phase.IDLE, "stop", "keep")
        return self._go(Phase.REVIEW, "stop")


class KeyReader:
    """Non-blocking keys from the terminal in cbreak mode (no Enter needed, no echo); the terminal's
    mode is restored on exit. :meth:`poll` returns the keys typed since the last call."""

    def __init__(self, stream: TextIO | None = None) -> None:
        self.stream = stream or sys.stdin
        self._saved: list | None = None

    def __enter__(self) -> KeyReader:
        import termios
        import tty

        if not self.stream.isatty():
            from tvfdit.config import ConfigError

            raise ConfigError(
                "the recorder reads its keys from a terminal, and stdin is not one; run it in a terminal, "
                "or pass --no-keys to start, stop and keep every episode automatically"
            )
        fd = self.stream.fileno()
        self._saved = termios.tcgetattr(fd)
        tty.setcbreak(fd)
        return self

    def __exit__(self, *exc: object) -> None:
        import termios

        if self._saved is not None:
            termios.tcsetattr(self.stream.fileno(), termios.TCSADRAIN, self._saved)
            self._saved = None

    def poll(self) -> list[str]:
        fd, keys = self.stream.fileno(), []
        while select.select([fd], [], [], 0)[0]:
            data = os.read(fd, 64)
            if not data:
                break
            keys.extend(data.decode(errors="ignore"))
        return keys


def percentiles_ms(x: Sequence[float] | np.ndarray) -> tuple[float, float]:
    """(p50, p99) of ``|x|`` in milliseconds (x in seconds); NaNs when empty."""
    a = np.abs(np.asarray(x, dtype=np.float64))
    if a.size == 0:
        return float("nan"), float("nan")
    return float(1e3 * np.percentile(a, 50)), float(1e3 * np.percentile(a, 99))


@dataclass(frozen=True)
class CameraLine:
    """One camera on the display: name, measured fps, frames dropped, state (``ok`` or why not)."""

    name: str
    fps: float
    dropped: int
    state: str


def format_status(
    phase: Phase,
    episode: int,
    kept: int,
    wanted: int,
    seconds: float,
    rate_hz: float,
    period_errors_s: Sequence[float],
    missed: int,
    cameras: Sequence[CameraLine] = (),
    *,
    keys: bool = True,
) -> list[str]:
    """The display's lines: phase, episode (the next one's number when idle) and kept/wanted, time in
    the episode, measured tick rate, tick period error p50 / p99 (recent ticks) and missed ticks, then
    one camera per entry with its rate, drops and state, then the keys (``keys``)."""
    p50, p99 = percentiles_ms(period_errors_s)
    lines = [
        f"[{phase.value.upper():>9}] episode {episode}  kept {kept}/{wanted}  {seconds:6.1f} s  "
        f"tick {rate_hz:5.1f} Hz  period error p50 {p50:.2f} p99 {p99:.2f} ms  missed {missed}",
    ]
    cams = "  ".join(f"{c.name} {c.fps:4.1f} fps drop {c.dropped}{'' if c.state == 'ok' else ' ' + c.state.upper()}"
                     for c in cameras)  # fmt: skip
    if cams:
        lines.append(f"  cameras: {cams}")
    if keys:
        lines.append(f"  keys: {KEYS_HELP}")
    return lines


class Display:
    """Redraws :func:`format_status` lines in place on a terminal (ANSI: cursor up, clear line), at
    most every ``period_s``; on a stream that is not a terminal it writes them as they come."""

    def __init__(self, stream: TextIO | None = None, period_s: float = 0.5) -> None:
        self.stream = stream or sys.stderr
        self.period_s = period_s
        self._shown = 0
        self._last = -float("inf")
        self._tty = self.stream.isatty()

    def due(self, now: float) -> bool:
        return now - self._last >= self.period_s

    def show(self, lines: list[str], now: float) -> None:
        self._last = now
        out = []
        if self._tty and self._shown:
            out.append(f"\x1b[{self._shown}F")  # back to the first line drawn last time
        out.extend(("\x1b[2K" if self._tty else "") + line + "\n" for line in lines)
        self.stream.write("".join(out))
        self.stream.flush()
        self._shown = len(lines)

    def message(self, text: str) -> None:
        """A line that stays (an episode kept or discarded), printed above the status block."""
        if self._tty and self._shown:
            self.stream.write(f"\x1b[{self._shown}F\x1b[J")
        self.stream.write(text + "\n")
        self.stream.flush()
        self._shown = 0
