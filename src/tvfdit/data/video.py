"""MP4 video through PyAV: a seeking frame reader and an H.264 episode writer.

A LeRobotDataset v3 video file holds several episodes back to back; a frame is located by its
timestamp ``from_timestamp + frame_index / fps``. :class:`VideoReader` keeps its container open,
seeks to the keyframe at or before the first wanted timestamp (or keeps decoding forward when the
wanted frame is only a few frames ahead) and matches decoded frames to timestamps within half a
frame period.
"""

from __future__ import annotations

import fractions
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import av
import numpy as np

from tvfdit.config import ConfigError
from tvfdit.data.errors import VideoDecodeError

# Keep decoding instead of seeking when the next wanted frame is at most this many frames ahead.
_FORWARD_FRAMES = 8


def decodable_codecs() -> set[str]:
    """Names of the codecs this PyAV build can decode among those datasets use."""
    names = {"h264", "libdav1d", "av1", "libaom-av1", "hevc", "vp9"}
    return {n for n in names if n in av.codecs_available}


class VideoReader:
    """Random access to the frames of one MP4 file, by timestamp (seconds).

    ``fps`` is the dataset frame rate; a decoded frame matches a wanted timestamp when they are less
    than half a frame period apart. ``read(ts)`` returns ``(N, H, W, 3)`` uint8 RGB.
    """

    def __init__(self, path: str | Path, fps: float) -> None:
        self.path = Path(path)
        self.fps = float(fps)
        self._tol = 0.5 / self.fps
        try:
            self._container = av.open(str(self.path))
            self._stream = self._container.streams.video[0]
        except (av.error.FFmpegError, IndexError, OSError) as e:
            raise VideoDecodeError(
                f"cannot open video {self.path}: {e}. The file is missing, truncated or not an MP4 with a "
                "video stream; re-download or re-encode it (decodable codecs here: "
                f"{sorted(decodable_codecs())})"
            ) from e
        self._stream.thread_type = "AUTO"
        self._decoder: Iterator[av.VideoFrame] | None = None
        self._last_time: float | None = None  # time of the last frame the decoder returned
        self.frames_decoded = 0  # counts decoded frames (to check that random access seeks)

    @property
    def duration(self) -> float:
        """Seconds covered by the stream (``frames / fps`` where the container knows the count)."""
        s = self._stream
        if s.frames:
            return s.frames / self.fps
        if s.duration is not None and s.time_base is not None:
            return float(s.duration * s.time_base)
        return float(self._container.duration or 0) / av.time_base

    @property
    def shape(self) -> tuple[int, int]:
        """``(H, W)`` of the frames."""
        return self._stream.codec_context.height, self._stream.codec_context.width

    def close(self) -> None:
        self._decoder = None
        self._container.close()

    def __enter__(self) -> VideoReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def read(self, timestamps: Sequence[float]) -> np.ndarray:
        """Frames at ``timestamps`` (any order, repeats allowed) -> ``(N, H, W, 3)`` uint8."""
        order = sorted(set(float(t) for t in timestamps))
        found = dict(zip(order, self.iter_timestamps(order)))
        return np.stack([found[float(t)] for t in timestamps])

    def iter_timestamps(self, timestamps: Iterable[float]) -> Iterator[np.ndarray]:
        """Yield ``(H, W, 3)`` uint8 frames at increasing ``timestamps``, decoding forward."""
        for ts in timestamps:
            if (
                self._decoder is None
                or self._last_time is None
                or not (
                    ts - self._last_time > self._tol * 0.5
                    and ts - self._last_time <= _FORWARD_FRAMES / self.fps
                )
            ):
                self._seek(ts)
            yield self._decode_until(ts)

    def _seek(self, ts: float) -> None:
        tb = self._stream.time_base
        try:
            self._container.seek(max(0, int((ts - self._tol) / tb)), stream=self._stream, backward=True)
        except av.error.FFmpegError as e:
            raise VideoDecodeError(f"cannot seek to t={ts:.4f}s in {self.path}: {e}") from e
        self._decoder = self._container.decode(self._stream)
        self._last_time = None

    def _decode_until(self, ts: float) -> np.ndarray:
        assert self._decoder is not None
        try:
            for frame in self._decoder:
                t = float(frame.pts * frame.time_base) if frame.pts is not None else float(frame.time)
                self._last_time = t
                self.frames_decoded += 1
                if t < ts - self._tol:
                    continue
                if t > ts + self._tol:
                    break
                return frame.to_ndarray(format="rgb24")
        except av.error.FFmpegError as e:
            self._decoder = None
            raise VideoDecodeError(f"decoding {self.path} near t={ts:.4f}s failed: {e}") from e
        self._decoder = None
        raise VideoDecodeError(
            f"no frame at t={ts:.4f}s in {self.path} (last decoded t={self._last_time}); "
            "the video is shorter than the episode metadata says or its timestamps are irregular. "
            "Re-encode the episode."
        )


@dataclass(frozen=True)
class VideoEncoding:
    """How episodes are encoded. ``lossless`` uses ``libx264rgb`` at crf 0 (bit-exact RGB).

    ``gop`` is the keyframe interval; small values make random access cheap (lerobot uses 2).
    """

    crf: int = 23
    gop: int = 2
    preset: str = "medium"
    lossless: bool = False

    def __post_init__(self) -> None:
        if not 0 <= self.crf <= 51:
            raise ConfigError(f"VideoEncoding.crf={self.crf} must be in [0, 51]")
        if self.gop < 1:
            raise ConfigError(f"VideoEncoding.gop={self.gop} must be >= 1")

    @property
    def encoder(self) -> str:
        return "libx264rgb" if self.lossless else "libx264"

    @property
    def pix_fmt(self) -> str:
        return "rgb24" if self.lossless else "yuv420p"

    def info(self, height: int, width: int, fps: int) -> dict:
        """The ``features[<camera>]["info"]`` entry of ``meta/info.json`` (lerobot's keys)."""
        return {
            "video.height": height,
            "video.width": width,
            "video.codec": "h264",
            "video.pix_fmt": self.pix_fmt,
            "video.fps": fps,
            "video.channels": 3,
            "has_audio": False,
            "video.g": self.gop,
            "video.crf": 0 if self.lossless else self.crf,
            "video.preset": self.preset,
            "video.fast_decode": 0,
            "video.video_backend": "pyav",
            "video.extra_options": {},
            "is_depth_map": False,
        }


class VideoWriter:
    """Append RGB frames ``(N, H, W, 3)`` uint8 to one MP4 file (several episodes back to back)."""

    def __init__(self, path: str | Path, fps: int, height: int, width: int, encoding: VideoEncoding) -> None:
        if not encoding.lossless and (height % 2 or width % 2):
            raise ValueError(
                f"yuv420p H.264 needs even frame sizes, got {height}x{width} for {path}; "
                "resize the images or use the lossless encoding"
            )
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.fps, self.height, self.width = int(fps), height, width
        self.n_frames = 0
        self.bytes_written = 0
        self._container = av.open(str(self.path), "w")
        self._stream = self._container.add_stream(encoding.encoder, rate=self.fps)
        self._stream.width, self._stream.height = width, height
        self._stream.pix_fmt = encoding.pix_fmt
        crf = "0" if encoding.lossless else str(encoding.crf)
        self._stream.options = {"crf": crf, "g": str(encoding.gop), "preset": encoding.preset}
        self._time_base = fractions.Fraction(1, self.fps)

    def write(self, frames: np.ndarray) -> None:
        """Append ``frames`` (N, H, W, 3) uint8 (or one (H, W, 3) frame)."""
        frames = np.asarray(frames)
        if frames.ndim == 3:
            frames = frames[None]
        if frames.dtype != np.uint8 or frames.shape[1:] != (self.height, self.width, 3):
            raise ValueError(
                f"frames for {self.path} must be uint8 (N, {self.height}, {self.width}, 3), "
                f"got {frames.dtype} {frames.shape}"
            )
        for img in frames:
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
            frame.pts, frame.time_base = self.n_frames, self._time_base
            self._mux(self._stream.encode(frame))
            self.n_frames += 1

    def close(self) -> None:
        self._mux(self._stream.encode())
        self._container.close()

    def _mux(self, packets: list) -> None:
        for p in packets:
            self.bytes_written += p.size
            self._container.mux(p)
