"""``TVFDiTPolicy``: frozen encoders + adapter + DiT action expert, trained by flow matching.

The observation and batch dictionaries are documented in :mod:`tvfdit.models.inputs`. The policy owns
its action normalisation (soft min-max bounds as buffers): ``compute_loss`` takes actions in robot
units and ``sample_actions`` returns them in robot units.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections import OrderedDict
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from tvfdit import flow
from tvfdit.config import PolicyConfig
from tvfdit.encoders import VisionLanguageEncoders
from tvfdit.layers import GatedRMSNorm
from tvfdit.models import inputs
from tvfdit.models.action_expert import ActionExpert
from tvfdit.models.adapter import Adapter
from tvfdit.models.checkpoint_meta import CHECKPOINT_FORMAT, CHECKPOINT_VERSION, read_checkpoint_meta
from tvfdit.normalize import MissingStatisticError, bounds_from_stats, normalize, unnormalize


class TVFDiTPolicy(nn.Module):
    def __init__(
        self, config: PolicyConfig, *, _saved_encoders: Path | None = None, _text_tower: bool = True
    ) -> None:
        super().__init__()
        self.config = config
        cfg = config
        self.encoders = VisionLanguageEncoders(cfg.encoder, saved=_saved_encoders, with_text=_text_tower)
        d = cfg.cond_width
        if cfg.encoder.is_smolvlm:  # baseline (i): VLM hidden states projected to the expert's width
            self.adapter = None
            self.cond_proj = nn.Sequential(nn.Linear(self.encoders.smolvlm2.out_dim, d), GatedRMSNorm(d))
        else:
            enc = self.encoders
            self.adapter = Adapter(
                cfg.adapter, enc.vision_dim, enc.text_dim, len(cfg.cameras), cfg.n_frames, enc.num_patches
            )
            self.cond_proj = None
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
        # the prompts the policy was trained on (set by the trainer; ``tvfdit eval``'s default prompt)
        self.trained_prompts: list[str] = []
        # prompt -> text features (L, Dt): precomputed ones of a deployment checkpoint (no text tower) ...
        self.prompt_table: dict[str, torch.Tensor] = {}
        # ... and, when ``cache_prompts``, the ``prompt_cache_size`` most recently used of those computed so
        # far (the text tower is frozen: they never change; the bound keeps a server fed with ever new
        # prompts from growing without end)
        self.cache_prompts = True
        self.prompt_cache_size = 64
        self._prompt_cache: OrderedDict[tuple[str, torch.device, torch.dtype], torch.Tensor] = OrderedDict()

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
        return _finite(self.action_low, self.action_high)

    def _bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        return _checked_bounds(
            self.action_low, self.action_high,
            "the policy has no action normalisation statistics: call policy.set_normalization(stats) with "
            "the training set's action statistics (min/max) before training, or load a trained checkpoint",
        )  # fmt: skip

    def _state_bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        return _checked_bounds(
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
        b = inputs.check_images(images, self.config)
        t, c = self.config.n_frames, len(self.config.cameras)
        stacked = torch.stack([images[cam] for cam in self.config.cameras], dim=2)  # (B, T, C, 3, H, W)
        feats = self.encoders.encode_images(stacked.flatten(0, 2))  # (B*T*C, P, Dv)
        return feats.view(b, t, c, *feats.shape[1:])

    def encode_prompts(self, prompts: list[str]) -> torch.Tensor:
        """B prompts -> frozen text features (B, L, Dt), each distinct prompt encoded once."""
        if self.encoders.text_tower is None:
            unknown = sorted({p for p in prompts if p not in self.prompt_table})
            if unknown:
                raise inputs.ObservationError(
                    f"prompt(s) {unknown} unknown to this deployment checkpoint, which has no text tower and "
                    f"knows only {sorted(self.prompt_table)}; export it again with these prompts "
                    "(save_pretrained(..., deploy_prompts=[...])) or use the full checkpoint"
                )
            return torch.stack([self.prompt_table[p] for p in prompts]).to(self.device)
        if not self.cache_prompts:
            return self.encoders.encode_text(prompts)
        key = lambda p: (p, self.device, self.encoders.text_tower.dtype)  # noqa: E731
        cache = self._prompt_cache
        new = sorted({p for p in prompts if key(p) not in cache})
        found = {p: cache[key(p)] for p in set(prompts) - set(new)}
        if new:
            found.update(zip(new, self.encoders.encode_text(new)))
        for p in dict.fromkeys(prompts):  # least recently used first out, beyond the bound
            cache[key(p)] = found[p]
            cache.move_to_end(key(p))
        while len(cache) > max(self.prompt_cache_size, 0):
            cache.popitem(last=False)
        return torch.stack([found[p] for p in prompts])

    def condition(self, obs: Mapping[str, Any]) -> torch.Tensor:
        """Condition tokens (B, N, D) of an observation (or a batch with cached features)."""
        cfg = self.config
        if cfg.encoder.is_smolvlm:
            b = inputs.check_images(obs.get("images"), cfg)
            prompts = inputs.check_prompts(obs.get("prompt"), b)
            stacked = torch.stack([obs["images"][cam] for cam in cfg.cameras], dim=2).flatten(
                1, 2
            )  # (B, T*C, 3, H, W)
            hidden = self.encoders.encode_joint(stacked, prompts)
            cond = self.cond_proj(hidden.to(self.cond_proj[0].weight.dtype))
        else:
            enc = self.encoders
            if "vision_features" in obs:
                b = inputs.check_features(obs, cfg, enc.vision_dim, enc.text_dim)
                vision = obs["vision_features"].to(self.device)
            else:
                b = inputs.check_images(obs.get("images"), cfg)
                vision = self.encode_images(obs["images"])
            if "text_features" in obs:
                text = obs["text_features"].to(self.device)
            else:
                text = self.encode_prompts(inputs.check_prompts(obs.get("prompt"), b))
            cond = self.adapter(vision, text)  # (B, L, D)
        state = inputs.check_state(obs, cfg, cond.shape[0])
        if state is not None:
            cond = torch.cat([cond, self.state_token(state, cond.dtype)], dim=1)
        return cond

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
        low, high = self._bounds()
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
    ) -> torch.Tensor:
        """Action chunk (B, H, A) float32 in robot units: 10 Euler steps from noise.

        The condition (encoders + adapter) and the cross-attention keys/values are computed once and
        reused by every denoising step.
        """
        cfg = self.config
        low, high = self._bounds()
        cond = self.condition(observation)
        kv = self.expert.precompute_kv(cond)
        b = cond.shape[0]
        noise = torch.randn(
            (b, cfg.chunk_size, cfg.action_dim), generator=generator, device=_gen_device(generator)
        )
        x = flow.euler_sample(
            lambda x_t, tau: self.expert(x_t, tau, kv=kv).float(),
            noise.to(self.device),
            num_steps or cfg.flow.num_steps,
        )
        return unnormalize(x.float(), low, high)

    def cast_weights(self, dtype: torch.dtype) -> TVFDiTPolicy:
        """Cast encoders, adapter and expert to ``dtype`` for inference; the normalisation bounds stay fp32."""
        for part in (self.encoders, self.adapter, self.cond_proj, self.state_proj, self.expert):
            if part is not None:
                part.to(dtype)
        self._prompt_cache.clear()
        return self

    # ------------------------------------------------------------------ bookkeeping
    def parameter_counts(self) -> dict[str, dict[str, int]]:
        """Parameters per component, split into trainable and frozen."""
        parts: dict[str, nn.Module] = {n: getattr(self.encoders, n) for n in self.encoders.parameter_counts()}
        if self.adapter is not None:
            parts["adapter"] = self.adapter
        if self.cond_proj is not None:
            parts["cond_proj"] = self.cond_proj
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
        from safetensors.torch import save_file

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.tmp-", dir=path.parent))
        try:
            meta = {
                "format": CHECKPOINT_FORMAT,
                "version": CHECKPOINT_VERSION,
                "encoder_weights": self.config.encoder.weights,
                "policy": self.config.to_dict(),
                "text_tower": deploy_prompts is None and self.encoders.text_tower is not None,
                **({"recorded_with": self.recorded_with} if self.recorded_with else {}),
                **({"trained_prompts": self.trained_prompts} if self.trained_prompts else {}),
            }
            (tmp / "config.json").write_text(json.dumps(meta, indent=2))
            norm = {"action": self.stats, **({"state": self.state_stats} if self.state_stats else {})}
            (tmp / "normalization.json").write_text(json.dumps(norm, indent=2))
            if meta["text_tower"]:
                tensors, tied = _untied(self.state_dict())
                save_file(tensors, str(tmp / "model.safetensors"), metadata=tied or None)
            else:
                self._save_deployment(tmp, deploy_prompts or sorted(self.prompt_table), save_file)
            self.encoders.save_extras(tmp / "encoders")
            _replace_dir(tmp, path)
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
        return path

    def _save_deployment(self, tmp: Path, prompts: list[str], save_file) -> None:
        if self.config.encoder.is_smolvlm:
            raise ValueError(
                "the SmolVLM2 baseline encodes images and prompt jointly: it has no text tower to drop"
            )
        if not prompts:
            raise ValueError("a deployment checkpoint without text tower needs deploy_prompts=[...]")
        feats = self.encode_prompts(list(prompts))  # (K, L, Dt)
        table = {f"prompt.{i}": f.detach().cpu().contiguous() for i, f in enumerate(feats)}
        save_file(table, str(tmp / "prompts.safetensors"), metadata={"prompts": json.dumps(list(prompts))})
        text = self.encoders.text_tower
        dropped = (
            {id(p) for p in text.parameters()} | {id(b) for b in text.buffers()}
            if text is not None
            else set()
        )
        state = {k: v.detach() for k, v in self.state_dict(keep_vars=True).items() if id(v) not in dropped}
        tensors, tied = _untied(state)
        save_file(tensors, str(tmp / "model.safetensors"), metadata=tied or None)

    @classmethod
    def from_pretrained(
        cls, path: str | os.PathLike, device: str | torch.device | None = None
    ) -> TVFDiTPolicy:
        """Load a checkpoint written by :meth:`save_pretrained` (never downloads anything)."""
        from safetensors.torch import load_model

        path = Path(path)
        meta = read_checkpoint_meta(path)
        config, text_tower = meta.policy_config, meta.text_tower
        policy = cls(config, _saved_encoders=path / "encoders", _text_tower=text_tower)
        weights = path / "model.safetensors"
        if not weights.is_file():
            raise FileNotFoundError(f"{path}: model.safetensors is missing")
        missing, unexpected = load_model(policy, str(weights), strict=False)
        if missing or unexpected:
            raise ValueError(
                f"{weights}: does not match the architecture in config.json "
                f"(missing {list(missing)[:5]}, unexpected {list(unexpected)[:5]})"
            )
        if not text_tower:
            policy.prompt_table = _load_prompt_table(path / "prompts.safetensors")
        policy.recorded_with, policy.trained_prompts = meta.recorded_with, meta.trained_prompts
        norm_file = path / "normalization.json"
        if norm_file.is_file():
            norm = json.loads(norm_file.read_text())
            policy.stats, policy.state_stats = norm.get("action", {}), norm.get("state", {})
        policy.eval()
        return policy.to(device) if device is not None else policy


def _finite(low: torch.Tensor, high: torch.Tensor) -> bool:
    return bool(torch.isfinite(low).all() and torch.isfinite(high).all())


def _checked_bounds(low: torch.Tensor, high: torch.Tensor, missing: str) -> tuple[torch.Tensor, torch.Tensor]:
    """``(low, high)`` in fp32, or :class:`MissingStatisticError` with ``missing`` while they are NaN.

    The check reads tensor values, so it runs eagerly only (a compiled training step would break its
    graph on it every step; the trainer sets the statistics before it compiles).
    """
    if not torch.compiler.is_compiling() and not _finite(low, high):
        raise MissingStatisticError(missing)
    return low.float(), high.float()


def _load_prompt_table(file: Path) -> dict[str, torch.Tensor]:
    from safetensors import safe_open

    if not file.is_file():
        raise FileNotFoundError(f"{file.parent}: deployment checkpoint without text tower lacks {file.name}")
    with safe_open(str(file), framework="pt") as f:
        prompts = json.loads(f.metadata()["prompts"])
        return {p: f.get_tensor(f"prompt.{i}") for i, p in enumerate(prompts)}


def _gen_device(generator: torch.Generator | None) -> torch.device:
    return generator.device if generator is not None else torch.device("cpu")


def _untied(state: Mapping[str, torch.Tensor]) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """``state`` ready for safetensors, and the names left out: a tensor tied under several names is stored
    once, under the first name in sorted order (as ``safetensors.torch.save_model`` does, so ``load_model``
    restores the tie). Unlike ``save_model`` this accepts tensors that are disjoint views of one buffer (the
    trainer keeps all trainable weights in one, :class:`~tvfdit.train.flat.FlatParameters`)."""
    tensors: dict[str, torch.Tensor] = {}
    tied: dict[str, str] = {}
    first: dict[tuple, str] = {}
    for name in sorted(state):
        t = state[name]
        key = (t.device, t.data_ptr(), t.dtype, tuple(t.shape), t.stride())
        if t.numel() and key in first:
            tied[name] = first[key]
            continue
        first.setdefault(key, name)
        tensors[name] = t.contiguous()
    return tensors, tied


def _replace_dir(src: Path, dst: Path) -> None:
    """Move the finished directory ``src`` to ``dst``, replacing an old ``dst`` only after ``src`` is complete."""
    if not dst.exists():
        os.replace(src, dst)
        return
    old = dst.with_name(f".{dst.name}.old-{os.getpid()}")
    os.replace(dst, old)
    os.replace(src, dst)
    shutil.rmtree(old, ignore_errors=True)
