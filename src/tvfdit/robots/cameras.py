"""Threaded capture of N cameras through OpenCV, latest frame wins, and a dead camera is an error.

One thread per camera grabs frames as the camera delivers them, converts them to RGB, resizes them
to the policy's size and keeps only the newest as a :class:`Frame` (image, capture time, sequence
number). :meth:`CameraSet.read` returns the newest frame of every camera at once; it never waits
for a camera and never hands out a frame it cannot vouch for. A camera is *failed* (and ``read``
raises :class:`CameraError` naming it) when

- it delivered no new frame for more than ``stale_periods`` of its frame periods (unplugged,
  driver stalled, a video file at its end), or
- its last ``frozen_frames`` frames were pixel-identical (a driver that keeps handing out the same
  buffer: a live sensor's noise makes two real frames differ), or
- it could not be opened or a read failed.

Sources (the ``source`` key of a ``[cameras.<name>]`` table in ``robot.toml``):

- a device index (``0``) or a device path (``"/dev/video0"``): V4L2 on Linux;
- a video file path: decoded at the table's ``fps`` (``loop = true`` rewinds at its end, otherwise
  the camera stops there and is reported);
- ``"generated"``: a moving test pattern at ``fps`` (``freeze_after`` / ``stop_after`` frames make it
  freeze or stop, to exercise the checks).

RealSense: its colour stream is a V4L2 device (``/dev/videoN``) and is read as one here;
``pyrealsense2`` (depth, hardware timestamps) is not used.

Frames are timestamped with ``time.perf_counter()`` right after the grab returns: the host's
monotonic clock, the same one the recorder's tick deadlines use.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tvfdit.config import ConfigError, did_you_mean

POLICY_CAMERAS: tuple[str, ...] = ("top", "left_wrist", "right_wrist")
_KEYS = ("source", "policy_name", "fps", "width", "height", "loop", "freeze_after", "stop_after")


class CameraError(RuntimeError):
    """A camera stopped, froze or failed; the message names it, says why and what to check."""


@dataclass(frozen=True)
class CameraConfig:
    """One camera: ``name`` (its table in ``robot.toml``), ``source`` (device index, ``/dev/videoN``,
    video file or ``"generated"``), the policy camera it feeds (``policy_name``), the capture rate
    and size it is asked for (``fps``, ``width``, ``height``; a device may pick the nearest it has)."""

    name: str
    source: int | str
    policy_name: str
    fps: float = 30.0
    width: int = 640
    height: int = 480
    loop: bool = False
    freeze_after: int | None = None
    stop_after: int | None = None

    def __post_init__(self) -> None:
        where = f"[cameras.{self.name}]"
        if self.policy_name not in POLICY_CAMERAS:
            raise ConfigError(
                f"{where} policy_name={self.policy_name!r} is not one of {list(POLICY_CAMERAS)}."
                + did_you_mean(str(self.policy_name), POLICY_CAMERAS)
            )
        if not (isinstance(self.source, int | str) and not isinstance(self.source, bool)):
            raise ConfigError(f"{where} source={self.source!r} must be a device index, a path or 'generated'")
        number = {"fps": (int, float), "width": (int,), "height": (int,), "loop": (bool,),
                  "freeze_after": (int, type(None)), "stop_after": (int, type(None))}  # fmt: skip
        for key, types in number.items():
            v = getattr(self, key)
            if not isinstance(v, types) or (isinstance(v, bool) and bool not in types):
                kinds = " or ".join(t.__name__ for t in types if t is not type(None))
                raise ConfigError(f"{where} {key}={v!r} must be of type {kinds}")
        if not 0 < self.fps <= 1000:
            raise ConfigError(f"{where} fps={self.fps} must be in (0, 1000]")
        if self.width < 2 or self.height < 2:
            raise ConfigError(f"{where} width x height = {self.width} x {self.height} must be >= 2 x 2")
        generated_only = [k for k in ("freeze_after", "stop_after") if getattr(self, k) is not None]
        if generated_only and self.source != "generated":
            raise ConfigError(f"{where} {generated_only} apply to source = 'generated' only")
        if self.kind == "file" and not Path(str(self.source)).expanduser().is_file():
            raise ConfigError(
                f"{where} source={self.source!r} is neither a device (an index, /dev/videoN), 'generated', "
                "nor an existing video file"
            )

    @property
    def kind(self) -> str:
        """``device``, ``file`` or ``generated``."""
        if isinstance(self.source, int) or str(self.source).startswith("/dev/"):
            return "device"
        return "generated" if self.source == "generated" else "file"

    @classmethod
    def from_table(cls, name: str, table: Mapping[str, Any]) -> CameraConfig:
        """Build from one ``[cameras.<name>]`` table; unknown keys are refused by name."""
        unknown = [k for k in table if k not in _KEYS]
        if unknown:
            hint = did_you_mean(unknown[0], _KEYS)
            raise ConfigError(f"[cameras.{name}] has unknown keys {unknown}; known: {list(_KEYS)}.{hint}")
        missing = [k for k in ("source", "policy_name") if k not in table]
        if missing:
            raise ConfigError(f"[cameras.{name}] lacks {missing} (e.g. source = 0, policy_name = 'top')")
        return cls(name=name, **dict(table))


@dataclass(frozen=True)
class Frame:
    """``image`` uint8 (H, W, 3) RGB at the policy's size; ``t_capture`` ``perf_counter`` seconds
    right after the grab; ``seq`` the camera's frame number from 0 (a repeated seq is not new)."""

    image: np.ndarray
    t_capture: float
    seq: int


@dataclass
class CameraStatus:
    """What :meth:`CameraSet.status` reports per camera: ``state`` is ``ok``, ``starting``, ``stale``,
    ``frozen`` or ``failed`` (``reason`` says why); ``fps`` is the measured rate over the last second
    or so; ``dropped`` counts frames missing between captures (a gap of n periods is n - 1 drops)."""

    name: str
    policy_name: str
    state: str
    frames: int
    fps: float
    dropped: int
    age_s: float
    reason: str = ""

    @property
    def ok(self) -> bool:
        return self.state == "ok"


class _Generated:
    """The ``generated`` test pattern: a per-camera gradient with a bar that moves every frame, paced
    to the camera's rate by deadlines (a frame whose slot has passed is skipped, as a camera would)."""

    def __init__(self, config: CameraConfig, index: int) -> None:
        self.config, self.n = config, 0
        h, w = config.height, config.width
        base = np.zeros((h, w, 3), dtype=np.uint8)
        base[..., index % 3] = np.linspace(30, 200, w, dtype=np.uint8)[None, :]
        base[..., (index + 1) % 3] = np.linspace(0, 120, h, dtype=np.uint8)[:, None]
        self.base = base
        self.period = 1.0 / config.fps
        self.t0: float | None = None
        self.slot = 0

    def read(self, stop: threading.Event) -> np.ndarray | None:
        c = self.config
        if c.stop_after is not None and self.n >= c.stop_after:
            stop.wait(0.05)  # delivers nothing from now on
            return None
        if self.t0 is None:
            self.t0 = time.perf_counter()
        self.slot += 1
        now = time.perf_counter()
        self.slot = max(self.slot, int((now - self.t0) / self.period))  # fell behind: skip those frames
        delay = self.t0 + self.slot * self.period - now
        if delay > 0 and stop.wait(delay):
            return None
        k = self.n if c.freeze_after is None else min(self.n, c.freeze_after)
        img = self.base.copy()
        x = (7 * k) % c.width
        img[:, x : x + 4] = 255  # the moving bar
        img[: min(8, c.height), :: max(c.width // 64, 1)] = (k * 37) % 256  # a row that changes every frame
        self.n += 1
        return img  # (H, W, 3) RGB

    def close(self) -> None:
        pass


class _OpenCV:
    """A device or a video file through ``cv2.VideoCapture`` (BGR -> RGB); a file is paced to ``fps``."""

    def __init__(self, config: CameraConfig) -> None:
        import cv2

        self.cv2, self.config = cv2, config
        src = config.source
        if config.kind == "device":
            self.cap = cv2.VideoCapture(src if isinstance(src, int) else str(src), cv2.CAP_V4L2)
            self.cap.set(cv2.CAP_PROP_FRAME_WIDTH, config.width)
            self.cap.set(cv2.CAP_PROP_FRAME_HEIGHT, config.height)
            self.cap.set(cv2.CAP_PROP_FPS, config.fps)
            self.cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # the newest frame, not a queue of old ones
        else:
            self.cap = cv2.VideoCapture(str(Path(str(src)).expanduser()))
        if not self.cap.isOpened():
            hint = (
                "check the cable and that the device exists (v4l2-ctl --list-devices) and is not in use"
                if config.kind == "device"
                else "check that OpenCV can decode the file"
            )
            raise CameraError(f"camera {config.name!r}: cannot open source {src!r}; {hint}")
        self.paced = config.kind == "file"
        self.period = 1.0 / config.fps
        self.next_t: float | None = None

    def read(self, stop: threading.Event) -> np.ndarray | None:
        if self.paced:
            now = time.perf_counter()
            self.next_t = now if self.next_t is None else self.next_t + self.period
            if self.next_t > now and stop.wait(self.next_t - now):
                return None
        ok, bgr = self.cap.read()
        if not ok and self.paced and self.config.loop:
            self.cap.set(self.cv2.CAP_PROP_POS_FRAMES, 0)
            ok, bgr = self.cap.read()
        if not ok:
            if self.paced:  # a file at its end: the camera has stopped (the checks report it)
                stop.wait(0.05)
                return None
            raise CameraError(
                f"camera {self.config.name!r}: reading a frame from {self.config.source!r} failed"
            )
        return self.cv2.cvtColor(bgr, self.cv2.COLOR_BGR2RGB)

    def close(self) -> None:
        self.cap.release()


@dataclass
class _Slot:
    """A camera's newest frame and its counters (guarded by the set's lock)."""

    frame: Frame | None = None
    frames: int = 0
    dropped: int = 0
    identical: int = 0  # consecutive frames equal to the one before
    times: deque = field(default_factory=lambda: deque(maxlen=64))
    error: str = ""


class CameraSet:
    """N cameras, one capture thread each. ``image_size`` (H, W) is the policy's; frames are resized to
    it (``cv2.INTER_AREA``). Use as a context manager, or :meth:`start` / :meth:`close`.

    ``read()`` -> ``{policy_name: Frame}``, raising :class:`CameraError` if a camera failed (see the
    module's docstring); :meth:`status` reports every camera for a display.
    """

    def __init__(
        self,
        cameras: list[CameraConfig] | tuple[CameraConfig, ...],
        image_size: tuple[int, int] = (224, 224),
        *,
        stale_periods: float = 5.0,
        frozen_frames: int = 15,
    ) -> None:
        if not cameras:
            raise ConfigError("CameraSet needs at least one camera ([cameras.<name>] tables in robot.toml)")
        seen: dict[str, str] = {}
        for c in cameras:
            if c.policy_name in seen:
                raise ConfigError(
                    f"[cameras.{c.name}] and [cameras.{seen[c.policy_name]}] both feed policy camera "
                    f"{c.policy_name!r}; give each a different policy_name"
                )
            seen[c.policy_name] = c.name
        if stale_periods <= 1 or frozen_frames < 2:
            raise ConfigError(f"CameraSet: stale_periods={stale_periods} must be > 1, frozen_frames >= 2")
        self.cameras = tuple(cameras)
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.stale_periods, self.frozen_frames = float(stale_periods), int(frozen_frames)
        self._slots = {c.policy_name: _Slot() for c in self.cameras}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._started_at = 0.0

    @classmethod
    def from_config(
        cls, tables: Mapping[str, Mapping[str, Any]], image_size: tuple[int, int] = (224, 224), **kw: Any
    ) -> CameraSet:
        """From the ``[cameras.<name>]`` tables of ``robot.toml`` (name -> table)."""
        return cls([CameraConfig.from_table(n, t) for n, t in tables.items()], image_size, **kw)

    @property
    def names(self) -> tuple[str, ...]:
        """The policy camera names, in the config's order."""
        return tuple(c.policy_name for c in self.cameras)

    # ------------------------------------------------------------------ threads
    def start(self) -> CameraSet:
        if self._threads:
            return self
        self._stop.clear()
        self._started_at = time.perf_counter()
        for i, c in enumerate(self.cameras):
            t = threading.Thread(target=self._capture, args=(c, i), name=f"camera-{c.name}", daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads.clear()

    def __enter__(self) -> CameraSet:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _capture(self, config: CameraConfig, index: int) -> None:
        import cv2

        slot, (h, w) = self._slots[config.policy_name], self.image_size
        period = 1.0 / config.fps
        try:
            source = _Generated(config, index) if config.kind == "generated" else _OpenCV(config)
        except Exception as e:
            with self._lock:
                slot.error = str(e)
            return
        previous: np.ndarray | None = None
        try:
            while not self._stop.is_set():
                raw = source.read(self._stop)
                if raw is None:
                    continue
                t = time.perf_counter()
                if raw.shape[:2] != (h, w):
                    raw = cv2.resize(raw, (w, h), interpolation=cv2.INTER_AREA)
                same = previous is not None and np.array_equal(previous, raw)  # at the policy's size: cheap
                previous = raw
                with self._lock:
                    last = slot.frame
                    if last is not None:
                        slot.dropped += max(round((t - last.t_capture) / period) - 1, 0)
                    slot.identical = slot.identical + 1 if same else 0
                    slot.frame = Frame(np.ascontiguousarray(raw), t, slot.frames)
                    slot.frames += 1
                    slot.times.append(t)
        except Exception as e:  # the camera is failed from now on; read() reports it
            with self._lock:
                slot.error = f"{type(e).__name__}: {e}"
        finally:
            source.close()

    # ------------------------------------------------------------------ reading
    def wait_ready(self, timeout_s: float = 5.0) -> None:
        """Block until every camera has delivered a frame; :class:`CameraError` naming those that did not."""
        end = time.perf_counter() + timeout_s
        while time.perf_counter() < end:
            st = self.status()
            failed = [s for s in st if s.state == "failed"]
            if failed:
                raise CameraError(_describe(failed))
            if all(s.frames > 0 for s in st):
                return
            time.sleep(0.01)
        late = [s.name for s in self.status() if s.frames == 0]
        raise CameraError(
            f"cameras {late} delivered no frame within {timeout_s:g} s of starting; check their "
            "source, cable and that no other program holds them"
        )

    def status(self, now: float | None = None) -> list[CameraStatus]:
        now = time.perf_counter() if now is None else now
        out = []
        with self._lock:
            for c in self.cameras:
                s = self._slots[c.policy_name]
                out.append(self._status(c, s, now))
        return out

    def _status(self, c: CameraConfig, s: _Slot, now: float) -> CameraStatus:
        period = 1.0 / c.fps
        last = s.frame.t_capture if s.frame is not None else self._started_at
        age = now - last
        fps = (len(s.times) - 1) / (s.times[-1] - s.times[0]) if len(s.times) > 1 else 0.0
        state, reason = "ok", ""
        if s.error:
            state, reason = "failed", s.error
        elif s.identical >= self.frozen_frames - 1:
            state, reason = "frozen", f"its last {s.identical + 1} frames are identical"
        elif s.frame is None:
            state = "starting"
        if state in ("ok", "starting") and age > self.stale_periods * period and self._threads:
            state, reason = "stale", f"no new frame for {age * 1e3:.0f} ms ({age / period:.1f} frame periods)"
        return CameraStatus(c.name, c.policy_name, state, s.frames, fps, s.dropped, age, reason)

    def read(self) -> dict[str, Frame]:
        """The newest frame of every camera, ``{policy_name: Frame}``; :class:`CameraError` if any camera
        is stale, frozen, failed or has not delivered a frame yet."""
        now = time.perf_counter()
        with self._lock:
            status = [self._status(c, self._slots[c.policy_name], now) for c in self.cameras]
            frames = {c.policy_name: self._slots[c.policy_name].frame for c in self.cameras}
        bad = [s for s in status if not s.ok]
        if bad:
            raise CameraError(_describe(bad))
        return frames  # type: ignore[return-value]


def _describe(bad: list[CameraStatus]) -> str:
    parts = [f"{s.name!r} ({s.policy_name}) is {s.state}: {s.reason or 'no frame yet'}" for s in bad]
    return (
        "camera "
        + "; ".join(parts)
        + ". Its frames are not used (never repeated); check the camera's cable, "
        "power and driver, then record again"
    )


def generated_tables(fps: float = 30.0, width: int = 640, height: int = 480) -> dict[str, dict[str, Any]]:
    """``[cameras.<name>]`` tables of three ``generated`` cameras, one per policy camera (the emulated
    robot's and the benchmark's cameras)."""
    names = {"top": "cam_high", "left_wrist": "cam_left_wrist", "right_wrist": "cam_right_wrist"}
    return {
        names[p]: {"source": "generated", "policy_name": p, "fps": fps, "width": width, "height": height}
        for p in POLICY_CAMERAS
    }
