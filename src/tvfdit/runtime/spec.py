"""What a policy consumes and produces, and the frame history that builds its input (numpy only).

The *model input* is the numpy observation one inference call needs, the same in-process and on
the wire::

    {"images": {camera: uint8 (T, H, W, 3)},   # frames t-(T-1)s .. t, oldest first
     "prompt": str,
     "state": float32 (S,)                     # only if state_dim > 0
     "tick": int,                              # the control tick of the newest frame (optional)
     "previous_actions": float32 (R, A),       # real-time chunking (optional, with "delay"): the
     "delay": int}                             #   previous chunk's actions from this tick on, and
                                               #   the ticks until the new chunk can act

and the output is a chunk of actions, float32 (H, A) in robot units. A model input without
``previous_actions`` asks for a chunk from scratch (every client before real-time chunking sent none).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from tvfdit.config import ConfigError
from tvfdit.errors import ObservationError  # the runtime's and the model's: one class

# Bounds of a model input that no real observation comes near. A state is in robot units (rad, m, N):
# beyond 1e6 it is a wrong unit or a corrupted reading, and the model's float arithmetic would
# overflow long before 3.4e38. A prompt is a task instruction; 2000 characters also bound the memory of
# the policy's prompt cache. A tick is echoed in the reply, so it must fit msgpack's 64-bit integers.
STATE_ABS_LIMIT = 1e6
MAX_PROMPT_CHARS = 2000
TICK_RANGE = (-(2**63), 2**63 - 1)


@dataclass(frozen=True)
class PolicySpec:
    """The parts of a policy config the runtime needs (built from ``policy.config`` or server metadata)."""

    cameras: tuple[str, ...] = ("top", "left_wrist", "right_wrist")
    n_frames: int = 3
    frame_stride: int = 1
    image_size: tuple[int, int] = (224, 224)
    action_dim: int = 14
    chunk_size: int = 32
    state_dim: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "cameras", tuple(self.cameras))
        object.__setattr__(self, "image_size", tuple(int(x) for x in self.image_size))
        checks = [
            (len(self.cameras) >= 1, f"PolicySpec.cameras={self.cameras} is empty; name at least one camera"),
            (self.n_frames >= 1, f"PolicySpec.n_frames={self.n_frames} must be >= 1"),
            (self.frame_stride >= 1, f"PolicySpec.frame_stride={self.frame_stride} must be >= 1 tick"),
            (
                len(self.image_size) == 2 and min(self.image_size) > 0,
                f"PolicySpec.image_size={self.image_size} must be (H, W) > 0",
            ),
            (self.action_dim >= 1, f"PolicySpec.action_dim={self.action_dim} must be >= 1"),
            (self.chunk_size >= 1, f"PolicySpec.chunk_size={self.chunk_size} must be >= 1"),
            (self.state_dim >= 0, f"PolicySpec.state_dim={self.state_dim} must be >= 0 (0 = no state input)"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ConfigError(msg)

    @property
    def history_len(self) -> int:
        """Frames kept per camera: ``(n_frames - 1) * frame_stride + 1``."""
        return (self.n_frames - 1) * self.frame_stride + 1

    @classmethod
    def from_policy(cls, policy: Any) -> PolicySpec:
        """Read the duck-typed ``policy.config`` (cameras, n_frames, ..., state_dim)."""
        c = policy.config
        return cls(
            cameras=tuple(c.cameras),
            n_frames=int(c.n_frames),
            frame_stride=int(getattr(c, "frame_stride", 1)),
            image_size=tuple(c.image_size),
            action_dim=int(c.action_dim),
            chunk_size=int(c.chunk_size),
            state_dim=int(getattr(c, "state_dim", 0)),
        )

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["cameras"], d["image_size"] = list(self.cameras), list(self.image_size)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> PolicySpec:
        names = cls.__dataclass_fields__
        return cls(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items() if k in names})


def validate_model_input(obs: Any, spec: PolicySpec) -> dict[str, Any]:
    """Check a model input against ``spec``; returns it with arrays as numpy. Raises ObservationError."""
    if not isinstance(obs, Mapping):
        raise ObservationError(f"observation must be a dict, got {type(obs).__name__}")
    images = obs.get("images")
    if not isinstance(images, Mapping):
        raise ObservationError("observation['images'] is missing or not a dict {camera: uint8 (T, H, W, 3)}")
    missing = [c for c in spec.cameras if c not in images]
    if missing:
        raise ObservationError(
            f"observation['images'] lacks cameras {missing}; the policy needs {list(spec.cameras)}"
        )
    want = (spec.n_frames, *spec.image_size, 3)
    out_images = {}
    for cam in spec.cameras:
        img = images[cam]
        if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.shape != want:
            got = f"{img.dtype} {img.shape}" if isinstance(img, np.ndarray) else type(img).__name__
            raise ObservationError(f"images[{cam!r}] is {got}; expected uint8 (T, H, W, 3) = {want}")
        out_images[cam] = img
    prompt = obs.get("prompt", "")
    if not isinstance(prompt, str):
        raise ObservationError(f"observation['prompt'] must be a str, got {type(prompt).__name__}")
    if len(prompt) > MAX_PROMPT_CHARS:
        raise ObservationError(
            f"observation['prompt'] has {len(prompt)} characters, more than {MAX_PROMPT_CHARS}; "
            "send the task instruction (a sentence), not a document"
        )
    out: dict[str, Any] = {"images": out_images, "prompt": prompt}
    if spec.state_dim > 0:
        out["state"] = check_state(obs.get("state"), spec.state_dim)
    if "tick" in obs:
        out["tick"] = check_tick(obs["tick"])
    if "previous_actions" in obs or "delay" in obs:
        out["previous_actions"], out["delay"] = check_prefix(
            obs.get("previous_actions"), obs.get("delay"), spec
        )
    return out


@dataclass(frozen=True)
class ActionLimits:
    """The joint range a policy's actions must lie in, widened by ``margin`` (a share of each joint's
    range): what a robot's safety layer would refuse, the server refuses first. ``low``/``high``: (A,)
    each, from a :class:`~tvfdit.runtime.robot.RobotDescription` (:meth:`of_robot`) or the training
    data's action range (:meth:`of_data`)."""

    low: tuple[float, ...]
    high: tuple[float, ...]
    margin: float = 0.25
    source: str = "the robot's joint limits"

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.low, np.float64), np.asarray(self.high, np.float64)
        if lo.shape != hi.shape or lo.ndim != 1 or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ConfigError(f"ActionLimits: low and high must be finite (A,) vectors, got {lo.shape} {hi.shape}")
        if not np.all(lo <= hi):
            raise ConfigError("ActionLimits: low must be <= high for every joint")
        if not (np.isfinite(self.margin) and 0 <= self.margin <= 10):
            raise ConfigError(f"ActionLimits.margin={self.margin!r} must be a share in [0, 10] of each range")

    @classmethod
    def of_robot(cls, description: Any, margin: float = 0.25) -> ActionLimits:
        return cls(tuple(description.joint_low), tuple(description.joint_high), margin,
                   f"the {description.name} joint limits")  # fmt: skip

    @classmethod
    def of_data(cls, low: Any, high: Any, margin: float = 0.5) -> ActionLimits:
        return cls(tuple(float(v) for v in low), tuple(float(v) for v in high), margin,
                   "the training data's action range")  # fmt: skip

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(A,) float64 each: the range widened by the margin."""
        lo, hi = np.asarray(self.low, np.float64), np.asarray(self.high, np.float64)
        pad = self.margin * np.maximum(hi - lo, 1e-6)
        return lo - pad, hi + pad

    def problem(self, actions: np.ndarray, what: str) -> str | None:
        """Why ``actions`` (..., A) lie beyond the widened range (naming the first joint), or None."""
        lo, hi = self.bounds()
        a = np.asarray(actions, np.float64)
        if a.shape[-1:] != lo.shape:
            return f"{what} has {a.shape[-1:]} joints, the limits {lo.shape}"
        bad = ~((a >= lo) & (a <= hi))  # NaN counts as beyond
        if not bad.any():
            return None
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        j = idx[-1]
        return (
            f"{what} has {int(bad.sum())} values beyond {self.source} widened by {self.margin:g} of each "
            f"range (first: {a[idx]:.6g} at joint {j}, allowed [{lo[j]:.4g}, {hi[j]:.4g}])"
        )


def check_prefix(actions: Any, delay: Any, spec: PolicySpec) -> tuple[np.ndarray, int]:
    """A real-time-chunking prefix: float (R, A) actions, 1 <= R <= H, finite and within
    ``STATE_ABS_LIMIT``, and an int delay 0 <= d <= H; returns (float32 (R, A), d)."""
    h, a = spec.chunk_size, spec.action_dim
    if not (isinstance(actions, np.ndarray) and actions.ndim == 2 and 1 <= actions.shape[0] <= h
            and actions.shape[1] == a and actions.dtype.kind == "f"):  # fmt: skip
        got = (
            f"{actions.dtype} {actions.shape}" if isinstance(actions, np.ndarray) else type(actions).__name__
        )
        raise ObservationError(
            f"observation['previous_actions'] is {got}; send the previous chunk's remaining actions as "
            f"float (R, A) with 1 <= R <= {h} and A = {a}, together with 'delay', or leave both out"
        )
    with np.errstate(over="ignore"):
        out = actions.astype(np.float32, copy=False)
    if not np.all(np.abs(out) <= STATE_ABS_LIMIT):
        raise ObservationError(
            f"observation['previous_actions'] has values that are not finite or beyond +-{STATE_ABS_LIMIT:g}"
        )
    if isinstance(delay, bool) or not isinstance(delay, (int, np.integer)) or not 0 <= delay <= h:
        raise ObservationError(
            f"observation['delay'] = {delay!r} is not an int in 0..{h}; send the ticks until the new chunk "
            "can act (with 'previous_actions'), or leave both out"
        )
    return out, int(delay)


def check_state(state: Any, state_dim: int) -> np.ndarray:
    """A float (S,) state with every value finite and within ``STATE_ABS_LIMIT``; returns float32."""
    if not isinstance(state, np.ndarray) or state.shape != (state_dim,) or state.dtype.kind != "f":
        raise ObservationError(
            f"observation['state'] must be float (S,) = ({state_dim},) because state_dim > 0, got "
            f"{getattr(state, 'shape', type(state).__name__)}"
        )
    with np.errstate(over="ignore"):
        out = state.astype(np.float32, copy=False)  # a float64 beyond float32's range becomes inf here
    bad = ~(np.abs(out) <= STATE_ABS_LIMIT)  # NaN compares False, so it is bad too
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ObservationError(
            f"observation['state'][{i}] = {state[i]!r} is not finite or beyond +-{STATE_ABS_LIMIT:g} "
            f"({int(bad.sum())} of {state_dim} values); send the measured joints in robot units "
            "(rad, m) and check the robot's sensors"
        )
    return out


def check_tick(tick: Any) -> int:
    """The control tick as an int: an integer (or an integral float) in the 64-bit range."""
    lo, hi = TICK_RANGE
    integral = isinstance(tick, (int, np.integer)) or (isinstance(tick, float) and tick.is_integer())
    if isinstance(tick, bool) or not integral or not lo <= tick <= hi:
        raise ObservationError(
            f"observation['tick'] = {tick!r} is not an integer in [-2**63, 2**63 - 1]; send the control "
            "tick of the newest frame (0, 1, 2, ...) or leave 'tick' out"
        )
    return int(tick)


def request_bytes(spec: PolicySpec) -> int:
    """The size of one full infer request for ``spec`` (images, state, a prompt, a real-time-chunking
    prefix and msgpack framing)."""
    h, w = spec.image_size
    images = len(spec.cameras) * spec.n_frames * h * w * 3
    prefix = 4 * spec.chunk_size * spec.action_dim
    return images + 8 * spec.state_dim + prefix + MAX_PROMPT_CHARS * 4 + 1024


class FrameHistory:
    """The last ``spec.history_len`` frames per camera, for the (T, H, W, 3) stack the policy takes.

    ``push`` is called every control tick (cheap: one copy per camera); ``snapshot`` returns the
    selected frames t-(T-1)s .. t as references and ``stack`` turns them into arrays (done in the
    inference thread). Before the history is full the first frame is repeated.
    """

    def __init__(self, spec: PolicySpec, copy: bool = True) -> None:
        self.spec = spec
        self.copy = copy
        self._frames: dict[str, deque[np.ndarray]] = {c: deque(maxlen=spec.history_len) for c in spec.cameras}

    def push(self, images: Mapping[str, np.ndarray]) -> None:
        """Append one frame per camera: ``images[camera]`` uint8 (H, W, 3). Extra cameras are ignored."""
        want = (*self.spec.image_size, 3)
        for cam in self.spec.cameras:
            img = images.get(cam)
            if img is None:
                raise ObservationError(
                    f"robot observation lacks camera {cam!r}; the policy needs {list(self.spec.cameras)}"
                )
            if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.shape != want:
                got = f"{img.dtype} {img.shape}" if isinstance(img, np.ndarray) else type(img).__name__
                raise ObservationError(
                    f"camera {cam!r} delivered {got}; the policy needs uint8 (H, W, 3) = {want}. "
                    "Configure the camera (or the robot's image_size) to the policy's image_size"
                )
        for cam in self.spec.cameras:
            self._frames[cam].append(np.array(images[cam], copy=True) if self.copy else images[cam])

    def __len__(self) -> int:
        return len(self._frames[self.spec.cameras[0]])

    def snapshot(self) -> dict[str, list[np.ndarray]]:
        """References to the T frames per camera, oldest first (first frame repeated while filling)."""
        if len(self) == 0:
            raise RuntimeError("FrameHistory.snapshot() before any push()")
        n, s = self.spec.n_frames, self.spec.frame_stride
        out = {}
        for cam, frames in self._frames.items():
            last = len(frames) - 1
            out[cam] = [frames[max(last - j * s, 0)] for j in range(n - 1, -1, -1)]
        return out

    @staticmethod
    def stack(snapshot: Mapping[str, list[np.ndarray]]) -> dict[str, np.ndarray]:
        """``{camera: [T x (H, W, 3)]}`` -> ``{camera: uint8 (T, H, W, 3)}``."""
        return {cam: np.stack(frames) for cam, frames in snapshot.items()}

    def clear(self) -> None:
        for frames in self._frames.values():
            frames.clear()
