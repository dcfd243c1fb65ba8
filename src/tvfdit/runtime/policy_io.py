"""The adapter between the numpy runtime and a torch policy (the only runtime module that imports torch).

It knows the policy only through its contract: ``policy.config`` (cameras, n_frames, frame_stride,
image_size, action_dim, chunk_size, state_dim) and ``policy.sample_actions(observation,
generator=None) -> (B, H, A)`` with ``observation = {"images": {camera: uint8 (B, T, 3, H, W)},
"prompt": list[str], "state"?: float32 (B, S)}``; a model input with ``previous_actions`` (real-time
chunking) also passes ``prefix=ChunkPrefix(...)``.
"""

from __future__ import annotations

import hashlib
import os
import time
from typing import Any

import numpy as np
import torch

from tvfdit.runtime.spec import PolicySpec, validate_model_input


def _policy_device(policy: Any) -> torch.device:
    if isinstance(getattr(policy, "device", None), torch.device):
        return policy.device
    params = getattr(policy, "parameters", None)
    if callable(params):
        for p in params():
            return p.device
    return torch.device("cpu")


class PolicyInference:
    """``infer(model_input) -> float32 (H, A)`` around a policy, for the runner and the server.

    ``seed`` seeds one ``torch.Generator`` for the flow-matching noise, so two adapters built with the
    same seed give the same sequence of chunks (None: torch's global RNG). ``default_prompt``: the one
    :meth:`warm_up` uses when given none (:func:`load_inference`: the checkpoint's). ``max_guidance``:
    the clip of the real-time-chunking guidance weight, for model inputs with ``previous_actions``.
    """

    def __init__(
        self,
        policy: Any,
        device: str | torch.device | None = None,
        seed: int | None = 0,
        default_prompt: str = "",
        max_guidance: float = 5.0,
    ) -> None:
        if not (np.isfinite(max_guidance) and max_guidance >= 0):
            raise ValueError(f"max_guidance={max_guidance!r} must be a finite number >= 0 (the paper: 5)")
        self.policy = policy
        self.max_guidance = float(max_guidance)
        self._default_prompt = default_prompt
        self.spec = PolicySpec.from_policy(policy)
        self.device = torch.device(device) if device is not None else _policy_device(policy)
        if hasattr(policy, "eval"):
            policy.eval()
        self.generator = None if seed is None else torch.Generator(self.device).manual_seed(seed)

    def batch(self, model_input: dict[str, Any]) -> dict[str, Any]:
        """Model input (numpy, one observation) -> the policy's observation (torch, B = 1)."""
        return self._batch(validate_model_input(model_input, self.spec))

    def _batch(self, obs: dict[str, Any]) -> dict[str, Any]:
        images = {}
        for cam, img in obs["images"].items():  # (T, H, W, 3) uint8
            arr = img if img.flags.writeable else img.copy()
            images[cam] = (
                torch.from_numpy(arr).permute(0, 3, 1, 2).unsqueeze(0).to(self.device)
            )  # (1, T, 3, H, W)
        batch: dict[str, Any] = {"images": images, "prompt": [obs["prompt"]]}
        if self.spec.state_dim > 0:
            batch["state"] = torch.from_numpy(obs["state"].copy()).unsqueeze(0).to(self.device)  # (1, S)
        return batch

    def __call__(self, model_input: dict[str, Any]) -> np.ndarray:
        obs = validate_model_input(model_input, self.spec)
        batch = self._batch(obs)
        kwargs: dict[str, Any] = {}
        if getattr(self.policy, "reuses_frames", False):  # InferenceEngine: encode only frames not seen yet
            kwargs["frame_ids"] = frame_ids(model_input["images"])
        context: Any = torch.inference_mode()
        if "previous_actions" in obs:  # real-time chunking: continue the previous chunk
            from tvfdit.flow import ChunkPrefix

            prev = torch.from_numpy(obs["previous_actions"].copy()).unsqueeze(0).to(self.device)  # (1, R, A)
            kwargs["prefix"] = ChunkPrefix(prev, obs["delay"], self.max_guidance)
            context = torch.no_grad()  # the guidance differentiates through the expert
        with context:
            actions = self.policy.sample_actions(batch, generator=self.generator, **kwargs)  # (1, H, A)
        want = (1, self.spec.chunk_size, self.spec.action_dim)
        if tuple(actions.shape) != want:
            raise RuntimeError(
                f"policy.sample_actions returned {tuple(actions.shape)}, expected (B, H, A) = {want}"
            )
        return actions[0].float().cpu().numpy()  # (H, A)

    def default_prompt(self) -> str:
        """The prompt sent when none is given (:func:`load_inference`: the first the checkpoint was
        exported (deployment) or trained with, else ``""``)."""
        return self._default_prompt

    def warm_up(self, prompt: str | None = None) -> float:
        """Run the model twice on blank frames before a robot depends on it; returns the seconds taken.

        ``prompt``: the one the robot will send (None: the first the checkpoint was trained or
        exported with, else ``""``).

        The first call of a process pays for lazy initialisation (thread pools, kernel selection, the
        prompt's text tokens, ``torch.compile``), which on a slow CPU can outlast the first seconds of a
        control loop: the robot would hold until it is done. The second call moves the frame history
        on by one, as every later control step does (the engine then encodes only the new frames,
        another compiled shape).
        A separate generator draws the noise, so the chunks after the warm-up are the ones a cold
        start would give. An error (e.g. a prompt a deployment checkpoint does not know) raises here,
        before the robot moves.
        """
        spec = self.spec
        prompt = self.default_prompt() if prompt is None else prompt
        levels = np.arange(spec.n_frames + 1, dtype=np.uint8) * (255 // (spec.n_frames + 1))
        frames = np.broadcast_to(levels[:, None, None, None], (spec.n_frames + 1, *spec.image_size, 3))
        images = {c: frames[:-1].copy() for c in spec.cameras}  # T distinct blank frames
        obs: dict[str, Any] = {"images": images, "prompt": prompt}
        if spec.state_dim > 0:
            obs["state"] = np.zeros(spec.state_dim, np.float32)
        saved, t0 = self.generator, time.perf_counter()
        try:
            self.generator = torch.Generator(self.device).manual_seed(0)
            self(obs)
            obs["images"] = {c: frames[1:].copy() for c in spec.cameras}  # the history moves on by one
            self(obs)
        finally:
            self.generator = saved
        return time.perf_counter() - t0


def set_model_threads(threads: int | None = None) -> int:
    """Set torch's intra-op threads for a model that shares the CPU with a control loop; returns it.

    ``None``: one thread fewer than the CPU has cores (at least one). The loop wakes every 20 ms; with
    every core in the model's thread pool, each wake-up stalls the pool at its next barrier. On a
    2-core CPU the ``tiny`` policy's chunk took 630-790 ms inside a running loop with two threads,
    against 91 ms alone, and 193 ms with one thread: the robot got a fresh chunk 4 times in 3 s
    instead of 15 (``tvfdit.runtime`` notes in the README).
    """
    n = max(1, (os.cpu_count() or 1) - 1) if threads is None else int(threads)
    if n < 1:
        raise ValueError(f"model threads must be >= 1, got {threads}")
    torch.set_num_threads(n)
    return n


def frame_ids(images: dict[str, np.ndarray]) -> dict[str, list[bytes]]:
    """Content keys of every frame, ``{camera: T digests}``: a frame keeps its key while it stays in the
    history, whoever sends it (a server needs no per-client state for the engine to reuse features)."""
    return {
        cam: [hashlib.blake2b(np.ascontiguousarray(f).data, digest_size=16).digest() for f in stack]
        for cam, stack in images.items()
    }


def load_inference(
    checkpoint: Any,
    device: str | None = "auto",
    seed: int | None = 0,
    dtype: str = "auto",
    max_guidance: float = 5.0,
) -> PolicyInference:
    """A checkpoint behind the optimised inference path (frame and prompt reuse, bf16 where it pays) on
    ``device`` (``auto`` or None: CUDA when present, :func:`~tvfdit.hardware.resolve_device`);
    ``max_guidance``: the real-time-chunking guidance clip (:class:`PolicyInference`)."""
    from tvfdit.hardware import resolve_device
    from tvfdit.models.checkpoint_meta import read_checkpoint_meta
    from tvfdit.models.inference import InferenceEngine, InferenceOptions
    from tvfdit.models.policy import TVFDiTPolicy

    prompt = read_checkpoint_meta(checkpoint).default_prompt
    policy = TVFDiTPolicy.from_pretrained(checkpoint, device=resolve_device(device))
    engine = InferenceEngine(policy, InferenceOptions(dtype=dtype))
    return PolicyInference(engine, seed=seed, default_prompt=prompt, max_guidance=max_guidance)
