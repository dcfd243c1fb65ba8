"""Emergency-stop triggers for a command line: ``SIGINT`` (Ctrl-C) and a key (``e``, space or Esc).

:class:`EStopTrigger` is a context manager around a run. A trigger only sets an event; a worker
thread then calls ``robot.estop()`` (never the signal handler itself: the e-stop takes the SDK's
locks, which the interrupted main thread may hold). The key is read from a terminal in cbreak mode
(no Enter needed); without a terminal (stdin a pipe or a file) only SIGINT triggers.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from collections.abc import Callable
from typing import Any

KEYS = ("e", " ", "\x1b")


class EStopTrigger:
    """While active, SIGINT or a key in :data:`KEYS` calls ``on_estop()`` if given (e.g. to end the
    control loop: it must return at once) and ``estop()``, once, in a thread. :attr:`reason` says
    what triggered. The keys are read from the terminal on stdin, or from ``key_fd`` if given (a
    pipe, a foot pedal's device)."""

    def __init__(self, estop: Callable[[], None], on_estop: Callable[[], None] | None = None,
                 keys: bool = True, key_fd: int | None = None) -> None:  # fmt: skip
        self.estop, self.on_estop, self.keys, self.key_fd = estop, on_estop, keys, key_fd
        self.reason: str | None = None
        self.done = threading.Event()
        self._fired = threading.Event()
        self._closing = threading.Event()
        self._old_handler: Any = None
        self._old_tty: Any = None
        self._threads: list[threading.Thread] = []

    def trigger(self, reason: str) -> None:
        """Ask for the e-stop (safe from a signal handler: it only sets an event)."""
        if not self._fired.is_set():
            self.reason = reason
            self._fired.set()

    def _worker(self) -> None:
        self._fired.wait()
        if self._closing.is_set() and self.reason is None:
            return
        try:
            if self.on_estop is not None:
                self.on_estop()  # first: a loop told to end is less likely to be mid-command
            self.estop()
        finally:
            self.done.set()

    def _keys(self, fd: int) -> None:
        import select

        while not self._closing.is_set():
            ready, _, _ = select.select([fd], [], [], 0.1)
            if ready:
                ch = os.read(fd, 1).decode(errors="ignore").lower()
                if ch in KEYS:
                    self.trigger(f"key {ch!r}")
                    return

    def __enter__(self) -> EStopTrigger:
        worker = threading.Thread(target=self._worker, name="tvfdit-estop", daemon=True)
        worker.start()
        self._threads.append(worker)
        if threading.current_thread() is threading.main_thread():
            self._old_handler = signal.signal(signal.SIGINT, lambda *_: self.trigger("SIGINT"))
        fd = self.key_fd
        if fd is None and self.keys and sys.stdin is not None and sys.stdin.isatty():
            import termios
            import tty

            fd = sys.stdin.fileno()
            self._old_tty = (fd, termios.tcgetattr(fd))
            tty.setcbreak(fd)
        if fd is not None:
            reader = threading.Thread(target=self._keys, args=(fd,), name="tvfdit-estop-keys", daemon=True)
            reader.start()
            self._threads.append(reader)
        return self

    def __exit__(self, *exc: object) -> None:
        self._closing.set()
        if self._old_handler is not None:
            signal.signal(signal.SIGINT, self._old_handler)
        if self._old_tty is not None:
            import termios

            termios.tcsetattr(self._old_tty[0], termios.TCSADRAIN, self._old_tty[1])
        if self._fired.is_set():
            self.done.wait(timeout=2.0)  # the e-stop in flight finishes before the robot is closed
        else:
            self._fired.set()  # lets the worker end without stopping anything
        for t in self._threads:
            t.join(timeout=0.5)
