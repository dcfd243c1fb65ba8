"""A numpy teleop source for the recorder's tests: leaders on a known trajectory, followers that lag
them (first order), images from a CameraSet or drawn from the tick; it logs what it handed out."""

from __future__ import annotations

import os
import signal
from pathlib import Path
from typing import Any

import numpy as np

from tvfdit.runtime.robot import aloha_description


class InjectedFault(RuntimeError):
    pass


class FakeTeleop:
    """``fail_at=(reset number, tick)``: raise :class:`InjectedFault` (or, with ``kill_when``, SIGKILL the
    process once that file exists) in that episode's tick. :attr:`log` holds, per tick since the last
    reset, the followers' joints observed and the leaders' joints returned; :attr:`logs` those of every
    reset (``logs[i]``: after reset i, 1-based; ``logs[0]``: before the first)."""

    def __init__(self, size: int = 16, cameras: Any = None, fail_at: tuple[int, int] | None = None,
                 kill_when: Path | None = None) -> None:  # fmt: skip
        self.description = aloha_description(image_size=(size, size))
        self.cameras, self.fail_at, self.kill_when = cameras, fail_at, kill_when
        self.size = size
        self.home = np.asarray(self.description.home, dtype=np.float32)
        self.resets, self.t, self.q = 0, 0, self.home.copy()
        self.logs: dict[int, list[tuple[np.ndarray, np.ndarray]]] = {0: []}
        self.log = self.logs[0]
        self.stopped = False

    def leader(self, t: int) -> np.ndarray:
        phase = 2 * np.pi * t / 50.0 + np.arange(14) + self.resets
        return (self.home + 0.2 * np.sin(phase)).astype(np.float32)

    def reset(self, seed: int | None = None) -> None:
        self.resets += 1
        self.t, self.q, self.seed = 0, self.home.copy(), seed
        self.log = self.logs[self.resets] = []

    def observe(self) -> dict[str, Any]:
        if self.cameras is not None:
            images = {k: f.image for k, f in self.cameras.read().items()}
        else:  # a flat grey level that encodes the tick (survives the video codec)
            level = (40 + 5 * self.t) % 200 + 20
            images = {
                c: np.full((self.size, self.size, 3), level, np.uint8) for c in self.description.cameras
            }
        return {"images": images, "qpos": self.q.copy(), "tick": self.t}

    def teleop_step(self) -> np.ndarray:
        if self.fail_at == (self.resets, self.t):
            if self.kill_when is not None:
                while not self.kill_when.exists():  # the kept episode is staged: now die
                    pass
                os.kill(os.getpid(), signal.SIGKILL)
            raise InjectedFault(f"injected at tick {self.t}")
        action = self.leader(self.t)
        self.log.append((self.q.copy(), action.copy()))
        self.q = self.q + 0.5 * (action - self.q)  # the followers follow
        self.t += 1
        return action

    def stop(self) -> None:
        self.stopped = True
