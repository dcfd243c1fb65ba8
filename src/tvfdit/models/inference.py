"""Inference without wasted work: what runs on the robot, every switch equal in output to the plain path.

- ``reuse_frames``: each camera frame is encoded, and its image tokens projected to the adapter's
  cross-attention keys/values, once; they are reused while the frame stays in the T-frame history
  (give ``frame_ids``: a control step then encodes and projects only the new frames);
- ``cache_prompts``: a prompt's text features are computed once;
- ``precompute_kv``: the cross-attention keys/values over the condition, and the AdaLN modulations of
  all denoising times, are computed once per chunk (the plain path recomputes them every step);
- ``dtype``: the weights are cast to bf16/fp16 (``auto``: bf16 on CUDA and on CPUs with bf16 matrix
  units, fp32 otherwise); the flow integration and the normalisation stay in fp32. On the CPU the
  SigLIP2 towers' tanh-approximate GELU becomes the exact (erf) GELU in bf16/fp16: the two differ by
  at most 4.7e-4, a rounding step of bf16 at most, and PyTorch's CPU kernel for the tanh form is
  about 4x slower in bf16 (2.8 vs 0.64 ms on a 588x3072 tensor, 2 threads);
- ``column_major``: on the CPU in fp32, every linear weight of the vision towers, the adapter and the
  expert is stored column-major (the same (out, in) tensor, its transpose contiguous), so MKL's sgemm
  multiplies without transposing it: at the expert's 32 rows this is 2-3x faster (32x2048x512: 2.76
  vs 0.97 ms, 2 threads, AVX-512 without bf16 units), at the encoders' 588 rows about 10%; the bf16
  path (oneDNN) does not depend on the layout. Values, shapes and state-dict keys are unchanged;
- ``compile``: ``torch.compile`` of the vision towers, the adapter and the action expert. On the CPU
  with inductor's freezing (the frozen weights become constants: pre-packed for the matrix units and
  folded), which takes the first chunk some tens of seconds;
- ``cuda_graphs``: the action expert in ``reduce-overhead`` mode, i.e. CUDA graphs for the denoising
  loop on a GPU.

Attention always runs on fused scaled-dot-product attention.
"""

from __future__ import annotations

import contextlib
import time
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

import torch

from tvfdit.flow import ChunkPrefix
from tvfdit.hardware import DTYPES, cpu_has_bf16_matmul, resolve_dtype
from tvfdit.models.conditioning import FrameHistory, FrameIds
from tvfdit.models.policy import TVFDiTPolicy


@dataclass(frozen=True)
class InferenceOptions:
    reuse_frames: bool = True
    cache_prompts: bool = True
    precompute_kv: bool = True
    dtype: Literal["auto", "fp32", "bf16", "fp16"] = "auto"
    column_major: bool = True
    compile: bool = False
    cuda_graphs: bool = False

    def __post_init__(self) -> None:
        if self.dtype not in ("auto", *DTYPES):
            raise ValueError(f"InferenceOptions.dtype={self.dtype!r}: use 'auto', 'fp32', 'bf16' or 'fp16'")


PLAIN = InferenceOptions(
    reuse_frames=False, cache_prompts=False, precompute_kv=False, dtype="fp32", column_major=False
)


def column_major_linears(module: torch.nn.Module) -> int:
    """Store the weight of every ``nn.Linear`` under ``module`` column-major: the same (out, in) values
    and shape, laid out as the contiguous (in, out) matrix transposed. ``F.linear`` then hands MKL an
    untransposed operand. Returns how many weights changed layout."""
    n = 0
    for m in module.modules():
        if isinstance(m, torch.nn.Linear) and m.weight.is_contiguous() and m.weight.shape[0] > 1:
            m.weight.data = m.weight.data.t().contiguous().t()
            n += 1
    return n


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _exact_gelu(module: torch.nn.Module) -> None:
    """Replace every transformers tanh-approximate GELU under ``module`` by the exact one (see the
    module docstring, ``dtype``)."""
    try:
        from transformers.activations import GELUTanh
    except ImportError:  # no transformers towers
        return
    for m in module.modules():
        if isinstance(getattr(m, "activation_fn", None), GELUTanh):
            m.activation_fn = torch.nn.GELU()


class InferenceEngine:
    """Runs a policy for deployment. Casts the policy's weights to the inference dtype in place.

    ``last_timings`` holds the seconds of the last chunk: ``encoders``, ``adapter``, ``denoise``, ``total``.
    """

    def __init__(self, policy: TVFDiTPolicy, options: InferenceOptions = InferenceOptions()) -> None:
        self.policy = policy.eval()
        self.options = options
        self.config = policy.config  # the policy contract the runtime relies on
        self.reuses_frames = options.reuse_frames
        self.dtype = resolve_dtype(options.dtype, policy.device)
        if self.dtype == torch.bfloat16 and policy.device.type == "cpu" and not cpu_has_bf16_matmul():
            warnings.warn(
                "dtype=bf16 on a CPU without bf16 matrix units (AMX / AVX512-BF16): its matmuls run "
                "several times slower than fp32 here; use dtype='auto' or 'fp32'",
                stacklevel=2,
            )
        policy.cast_weights(self.dtype)
        if self.dtype != torch.float32 and policy.device.type == "cpu":
            _exact_gelu(policy.encoders)
        self.column_major_weights = 0  # linear weights stored column-major (CPU fp32 only)
        if options.column_major and self.dtype == torch.float32 and policy.device.type == "cpu":
            for part in self._dense_parts():
                self.column_major_weights += column_major_linears(part)
        policy.prompts.cache_enabled = options.cache_prompts
        self.history = FrameHistory()  # per frame, its adapter keys/values while it stays in the history
        self.frames_encoded = 0  # images that went through the encoders (for tests and benchmarks)
        self.last_timings: dict[str, float] = {}
        self._velocity = policy.expert
        self._freeze = False  # inductor freezing while compiled modules run (and so compile)
        if options.compile or options.cuda_graphs:
            self._compile(options)

    def _compile(self, options: InferenceOptions) -> None:
        policy = self.policy
        kw: dict[str, Any] = {"dynamic": False}
        # CPU: the weights are constants here, so inductor's freezing pre-packs them for the matrix
        # units and folds them. It has to be on in inductor's config when a graph compiles, i.e. at
        # the first calls: ``torch.compile(options={"freezing": True})`` is not enough (the linears
        # then stay ``addmm`` on unpacked weights).
        self._freeze = self.device.type == "cpu"
        if options.compile:  # in place: the modules keep their names and state-dict keys
            for module in (*policy.encoders.vision_towers, *policy.conditioner.compiled_parts()):
                module.compile(**kw)
        if options.cuda_graphs:
            kw = {"dynamic": False, "mode": "reduce-overhead"}
        self._velocity = torch.compile(policy.expert, **kw)

    def _dense_parts(self) -> list[torch.nn.Module]:
        """The modules a chunk runs through (the text tower is not: prompts are encoded once)."""
        p = self.policy
        parts = (*p.encoders.vision_towers, *p.conditioner.parts().values(), p.state_proj, p.expert)
        return [m for m in parts if m is not None]

    @property
    def device(self) -> torch.device:
        return self.policy.device

    # -------------------------------------------------------------- condition
    def condition(self, observation: Mapping[str, Any], frame_ids: FrameIds | None = None) -> torch.Tensor:
        """Condition tokens (B, N, D), timing encoders and adapter separately.

        With ``reuse_frames`` and ``frame_ids``, a frame seen before is neither encoded nor projected
        again: the engine keeps each frame's adapter keys/values (:meth:`Adapter.frame_kv`) while it
        stays in the history, and completes them for the slot it has moved to.
        """
        policy = self.policy
        t0 = time.perf_counter()
        history = self.history if self.options.reuse_frames and frame_ids is not None else None
        encoded = policy.conditioner.encode(observation, policy.encoders, policy.prompts, history, frame_ids)
        self.frames_encoded += encoded.images
        _sync(self.device)
        t1 = time.perf_counter()
        cond = policy.with_state(policy.conditioner(encoded), observation)
        _sync(self.device)
        self.last_timings.update(encoders=t1 - t0, adapter=time.perf_counter() - t1)
        return cond

    # -------------------------------------------------------------- sampling
    @torch.no_grad()
    def sample_actions(
        self,
        observation: Mapping[str, Any],
        generator: torch.Generator | None = None,
        frame_ids: FrameIds | None = None,
        prefix: ChunkPrefix | None = None,
    ) -> torch.Tensor:
        """Action chunk (B, H, A) float32 in robot units, as ``TVFDiTPolicy.sample_actions``.

        ``prefix``: continue the previous chunk (real-time chunking). Its guided steps reuse the
        chunk's precomputed keys/values and modulations, and run the eager expert (the compiled one is
        built for inference without autograd).
        """
        with self._compile_context():
            return self._sample_actions(observation, generator, frame_ids, prefix)

    def _compile_context(self) -> contextlib.AbstractContextManager:
        if not self._freeze:
            return contextlib.nullcontext()
        import torch._inductor.config as inductor_config

        return inductor_config.patch(freezing=True)

    def _sample_actions(
        self,
        observation: Mapping[str, Any],
        generator: torch.Generator | None,
        frame_ids: FrameIds | None,
        prefix: ChunkPrefix | None = None,
    ) -> torch.Tensor:
        policy, cfg = self.policy, self.policy.config
        policy.action_bounds()  # fail before the encoders run
        start = time.perf_counter()
        cond = self.condition(observation, frame_ids)
        t_denoise = time.perf_counter()
        if self.options.precompute_kv:
            b, n = cond.shape[0], cfg.flow.num_steps
            kv = policy.expert.precompute_kv(cond)
            taus = torch.tensor([1.0 - i / n for i in range(n)], device=self.device).repeat_interleave(b)
            mods = policy.expert.time_modulations(taus)  # all steps at once: (n*B, 6D) per block

            def velocity(x: torch.Tensor, tau: torch.Tensor, step: int) -> torch.Tensor:
                step_mods = [m[step * b : (step + 1) * b] for m in mods]
                return self._expert()(x, tau, kv=kv, mods=step_mods).float()
        else:
            velocity = lambda x, tau, step: self._expert()(x, tau, cond=cond).float()  # noqa: E731
        actions = policy.denoise(velocity, cond.shape[0], generator, prefix=prefix)
        _sync(self.device)
        end = time.perf_counter()
        self.last_timings.update(denoise=end - t_denoise, total=end - start)
        return actions

    def _expert(self) -> Any:
        """The expert a denoising step runs: the compiled one, or the eager one for a guided step
        (autograd on)."""
        return self.policy.expert if torch.is_grad_enabled() else self._velocity

    def reset(self) -> None:
        """Forget the frame history (a new episode)."""
        self.history.reset()
