"""``TVFDiTPolicy``: frozen encoders + a conditioner + DiT action expert, trained by flow matching.

The conditioner (:mod:`tvfdit.models.conditioning`) makes the condition tokens of images and prompt: the
adapter (and the optional read-out) or, for the SmolVLM2 baseline, a projection of its hidden states.
The observation and batch dictionaries are documented in :mod:`tvfdit.models.inputs`. The policy owns
its action normalisation (soft min-max bounds as buffers): ``compute_loss`` takes actions in robot
units and ``sample_actions`` returns them in robot units.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from tvfdit import flow
from tvfdit.config import PolicyConfig
from tvfdit.encoders import VisionLanguageEncoders
from tvfdit.models import inputs
from tvfdit.models.action_expert import ActionExpert
from tvfdit.models.conditioning import Conditioner, build_conditioner, encode_images
from tvfdit.models.normalization import checked_bounds, finite
from tvfdit.models.pretrained import load_policy, save_policy
from tvfdit.models.prompts import PromptFeatures
from tvfdit.normalize import bounds_from_stats, normalize, unnormalize

Velocity = Callable[[torch.Tensor, torch.Tensor, int], torch.Tensor]


class TVFDiTPolicy(nn.Module):
    def __init__(
        self, config: PolicyConfig, *, _saved_encoders: Path | None = None, _text_tower: bool = True
    ) -> None:
        super().__init__()
        self.config = config
        cfg = config
        self.encoders = VisionLanguageEncoders(cfg.encoder, saved=_saved_encoders, with_text=_text_tower)
        # the trainable share of the condition: the adapter (and read-out), or SmolVLM2's projection
        self.conditioner: Conditioner = build_conditioner(cfg, self.encoders)
        d = cfg.cond_width
        self.state_proj = nn.Linear(cfg.state_dim, d) if cfg.state_dim else None
        self.expert = ActionExpert(cfg.expert, cfg.action_dim, cfg.chunk_size)
        self.register_buffer("action_low", torch.full((cfg.action_dim,), float("nan")))
        self.register_buffer("action_high", torch.full((cfg.action_dim,), float("nan")))
        if cfg.state_dim:  # the state token's input is normalised like the actions
            self.register_buffer("state_low", torch.full((cfg.state_dim,), float("nan")))
            self.register_buffer("state_high", torch.full((cfg.state_dim,), float("nan")))
        self.stats: dict[str, list[float]] = {}
        self.state_stats: dict[str, list[float]] = {}
        # how the training data was recorded (a simulated dataset's ``tvfdit.record_config``: task, image
        # size, cameras and their fields of view), kept so an evaluation can rebuild the same cameras
        self.recorded_with: dict[str, Any] = {}
        # the robot of the training data (tvfdit.robots.embodiment.robot_record; set by the trainer)
        self.robot: dict[str, Any] = {}
        # the prompts the policy was trained on (set by the trainer; ``tvfdit eval``'s default prompt)
        self.trained_prompts: list[str] = []
        # prompt -> text features: cached, or a deployment checkpoint's table (no text tower)
        self.prompts = PromptFeatures(self.encoders)

    @property
    def adapter(self) -> nn.Module | None:
        """The adapter (None for the SmolVLM2 baseline, which has none)."""
        return self.conditioner.parts().get("adapter")

    @property
    def prompt_table(self) -> dict[str, torch.Tensor]:
        """A deployment checkpoint's prompts and their text features (empty with a text tower)."""
        return self.prompts.table

    # ------------------------------------------------------------------ normalisation
    def set_normalization(
        self, stats: Mapping[str, Any], state_stats: Mapping[str, Any] | None = None
    ) -> None:
        """Action statistics of the training set (``min``/``max``, or ``q01``/``q99`` for quantile mode),
        and, for a policy with a state token (``state_dim > 0``), those of the state."""
        cfg = self.config
        low, high = bounds_from_stats(stats, cfg.normalization, cfg.norm_margin)
        if low.numel() != cfg.action_dim:
            raise ValueError(
                f"action statistics have {low.numel()} dims, the policy has action_dim={cfg.action_dim}"
            )
        if state_stats is not None:
            if not cfg.state_dim:
                raise ValueError("state statistics given, but the policy has no state token (state_dim=0)")
            s_low, s_high = bounds_from_stats(state_stats, cfg.normalization, cfg.norm_margin)
            if s_low.numel() != cfg.state_dim:
                raise ValueError(
                    f"state statistics have {s_low.numel()} dims, the policy has state_dim={cfg.state_dim}"
                )
            self.state_low.copy_(s_low)
            self.state_high.copy_(s_high)
            self.state_stats = {k: np.asarray(v, dtype=np.float64).tolist() for k, v in state_stats.items()}
        self.action_low.copy_(low)
        self.action_high.copy_(high)
        self.stats = {k: np.asarray(v, dtype=np.float64).tolist() for k, v in stats.items()}

    @property
    def has_normalization(self) -> bool:
        return finite(self.action_low, self.action_high)

    def action_bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The actions' normalisation bounds (A,) each, fp32; an error while they are not set."""
        return checked_bounds(
            self.action_low, self.action_high,
            "the policy has no action normalisation statistics: call policy.set_normalization(stats) with "
            "the training set's action statistics (min/max) before training, or load a trained checkpoint",
        )  # fmt: skip

    def _state_bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        return checked_bounds(
            self.state_low, self.state_high,
            f"the policy has a state token (state_dim={self.config.state_dim}) but no state "
            "normalisation statistics: call policy.set_normalization(action_stats, state_stats) with "
            "the training set's state statistics, or load a trained checkpoint",
        )  # fmt: skip

    # ------------------------------------------------------------------ conditioning
    @property
    def device(self) -> torch.device:
        return self.action_low.device

    def encode_images(self, images: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """{camera: uint8 (B, T, 3, H, W)} -> frozen features (B, T, C, P, Dv)."""
        return encode_images(images, self.encoders, self.config)

    def encode_prompts(self, prompts: list[str]) -> torch.Tensor:
        """B prompts -> frozen text features (B, L, Dt), each distinct prompt encoded once."""
        return self.prompts(prompts, self.device)

    def condition(self, obs: Mapping[str, Any]) -> torch.Tensor:
        """Condition tokens (B, N, D) of an observation (or a batch with cached features)."""
        cond = self.conditioner(self.conditioner.encode(obs, self.encoders, self.prompts))
        return self.with_state(cond, obs)

    def with_state(self, cond: torch.Tensor, obs: Mapping[str, Any]) -> torch.Tensor:
        """``cond`` (B, N, D) and, for a policy with a state token, the observation's (B, N + 1, D)."""
        state = inputs.check_state(obs, self.config, cond.shape[0])
        if state is None:
            return cond
        return torch.cat([cond, self.state_token(state, cond.dtype)], dim=1)

    def state_token(self, state: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
        """Robot state (B, S) in robot units -> the condition's state token (B, 1, D)."""
        s_low, s_high = self._state_bounds()
        state = normalize(state.to(self.device).float(), s_low, s_high)  # (B, S) in [-1, 1]
        return self.state_proj(state.to(dtype)).unsqueeze(1)

    # ------------------------------------------------------------------ training
    def compute_loss(
        self, batch: Mapping[str, Any], generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """Flow-matching loss (fp32 scalar) over the valid steps, and metrics."""
        loss = self.flow_loss(batch, generator)
        return loss, {"loss": float(loss.detach())}

    def flow_loss(self, batch: Mapping[str, Any], generator: torch.Generator | None = None) -> torch.Tensor:
        """The flow-matching loss alone: no host sync, so a compiled training step has no graph break."""
        cfg = self.config
        b = inputs.batch_size_of(batch, cfg)
        actions, pad = inputs.check_actions(batch, cfg, b)
        low, high = self.action_bounds()
        target_actions = normalize(actions.to(self.device).float(), low, high)  # (B, H, A) in [-1, 1]
        noise = torch.randn(target_actions.shape, generator=generator, device=_gen_device(generator))
        noise = noise.to(self.device)
        tau = flow.sample_time(
            b,
            beta_a=cfg.flow.beta_a,
            beta_b=cfg.flow.beta_b,
            scale=cfg.flow.time_scale,
            offset=cfg.flow.time_offset,
            generator=generator,
        ).to(self.device)
        x_tau = flow.interpolate(target_actions, noise, tau)
        u = flow.velocity_target(target_actions, noise)
        v = self.expert(x_tau, tau, cond=self.condition(batch))
        return flow.masked_mse(v, u, pad.to(self.device) if pad is not None else None)

    # ------------------------------------------------------------------ inference
    @torch.no_grad()
    def sample_actions(
        self,
        observation: Mapping[str, Any],
        generator: torch.Generator | None = None,
        num_steps: int | None = None,
        prefix: flow.ChunkPrefix | None = None,
    ) -> torch.Tensor:
        """Action chunk (B, H, A) float32 in robot units: 10 Euler steps from noise.

        The condition (encoders + adapter) and the cross-attention keys/values are computed once and
        reused by every denoising step. ``prefix``: continue the previous chunk (real-time chunking,
        :func:`tvfdit.flow.guided_euler_sample`); needs autograd, so not under ``torch.inference_mode``.
        """
        self.action_bounds()  # fail before the encoders run
        cond = self.condition(observation)
        kv = self.expert.precompute_kv(cond)
        return self.denoise(
            lambda x_t, tau, step: self.expert(x_t, tau, kv=kv).float(),
            cond.shape[0], generator, num_steps, prefix,
        )  # fmt: skip

    def denoise(
        self,
        velocity: Velocity,
        batch: int,
        generator: torch.Generator | None = None,
        num_steps: int | None = None,
        prefix: flow.ChunkPrefix | None = None,
    ) -> torch.Tensor:
        """Action chunk (B, H, A) float32 in robot units: Euler steps of ``velocity(x, tau, step)`` from
        noise drawn from ``generator``, guided towards ``prefix`` when one is given."""
        cfg = self.config
        low, high = self.action_bounds()
        noise = torch.randn(
            (batch, cfg.chunk_size, cfg.action_dim), generator=generator, device=_gen_device(generator)
        )
        steps = num_steps or cfg.flow.num_steps
        if prefix is None:
            x = flow.euler_sample(velocity, noise.to(self.device), steps)
        else:
            if prefix.actions.shape[0] != batch or prefix.actions.shape[2] != cfg.action_dim:
                raise ValueError(
                    f"ChunkPrefix.actions has shape {tuple(prefix.actions.shape)}; the policy needs "
                    f"(B, R, A) = ({batch}, R, {cfg.action_dim})"
                )
            to_flow = lambda a: normalize(a.to(self.device), low, high)  # noqa: E731  (robot units -> [-1, 1])
            target, weights = prefix.target_and_weights(cfg.chunk_size, to_flow)
            x = flow.guided_euler_sample(
                velocity, noise.to(self.device), steps, target, weights, prefix.max_guidance
            )
        return unnormalize(x.float(), low, high)

    def cast_weights(self, dtype: torch.dtype) -> TVFDiTPolicy:
        """Cast encoders, adapter and expert to ``dtype`` for inference; the normalisation bounds stay fp32."""
        for part in (self.encoders, self.conditioner, self.state_proj, self.expert):
            if part is not None:
                part.to(dtype)
        self.prompts.clear_cache()
        return self

    # ------------------------------------------------------------------ bookkeeping
    def parameter_counts(self) -> dict[str, dict[str, int]]:
        """Parameters per component, split into trainable and frozen."""
        parts: dict[str, nn.Module] = {n: getattr(self.encoders, n) for n in self.encoders.parameter_counts()}
        parts.update(self.conditioner.parts())
        if self.state_proj is not None:
            parts["state_proj"] = self.state_proj
        parts["action_expert"] = self.expert
        out = {}
        for name, mod in parts.items():
            ps = list(mod.parameters())
            out[name] = {
                "total": sum(p.numel() for p in ps),
                "trainable": sum(p.numel() for p in ps if p.requires_grad),
                "frozen": sum(p.numel() for p in ps if not p.requires_grad),
            }
        out["total"] = {k: sum(v[k] for v in out.values()) for k in ("total", "trainable", "frozen")}
        return out

    def save_pretrained(self, path: str | os.PathLike, deploy_prompts: list[str] | None = None) -> Path:
        """Write ``config.json``, ``model.safetensors``, ``normalization.json`` and the encoders' configs and
        tokenizers to ``path``, atomically: a crash mid-write leaves any previous checkpoint there intact.

        ``deploy_prompts``: a deployment checkpoint for a fixed prompt set. The prompts' text features are
        stored (``prompts.safetensors``) and the text tower is left out (for ``paper``: 282M parameters less).
        """
        return save_policy(self, path, deploy_prompts)

    @classmethod
    def from_pretrained(
        cls, path: str | os.PathLike, device: str | torch.device | None = None
    ) -> TVFDiTPolicy:
        """Load a checkpoint written by :meth:`save_pretrained` (never downloads anything)."""
        return load_policy(cls, path, device)


def _gen_device(generator: torch.Generator | None) -> torch.device:
    return generator.device if generator is not None else torch.device("cpu")
