"""The trainer: AdamW + gradient accumulation + clipping + EMA, through Hugging Face Accelerate.

One process or many (``accelerate launch -m tvfdit train ...``): every process holds a replica,
takes its own shard of each micro-batch (:class:`~tvfdit.train.batches.ResumableBatchSampler`) and
gradients are averaged by DDP on the optimizer-update micro-batch only. Checkpoints hold everything an
exact resume needs (weights, EMA, optimizer, schedule position, every RNG, the data position).
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Mapping, Sequence
from contextlib import nullcontext
from pathlib import Path
from typing import Any

import torch
from torch import nn

from tvfdit.config import PolicyConfig
from tvfdit.data.stats import policy_stats, pooled_stats
from tvfdit.data.windows import SampleConfig
from tvfdit.hardware import resolve_dtype
from tvfdit.models import TVFDiTPolicy
from tvfdit.robots.embodiment import training_robot
from tvfdit.train import checkpoint as ckpt
from tvfdit.train import trainer_state
from tvfdit.train.batches import ResumableBatchSampler, build_split, to_device, val_subset
from tvfdit.train.config import TrainConfig, lr_at
from tvfdit.train.datasets import DatasetSpec, check_compatible, dataset_specs, shared_record_config
from tvfdit.train.ema import EMA
from tvfdit.train.flat import FlatParameters
from tvfdit.train.resume import check_resumable, check_run_dir, clear_run_dir, datasets_signature
from tvfdit.train.run_log import RunLog
from tvfdit.train.validation import validation_loss


class PolicyLoss(nn.Module):
    """``forward(batch, generator) -> loss``: the policy's flow-matching loss as a module DDP can wrap."""

    def __init__(self, policy: TVFDiTPolicy) -> None:
        super().__init__()
        self.policy = policy

    def forward(self, batch: Mapping[str, Any], generator: torch.Generator) -> torch.Tensor:
        return self.policy.flow_loss(batch, generator)


def seeded_policy(config: PolicyConfig, seed: int) -> TVFDiTPolicy:
    """A fresh policy; random encoder weights come from ``seed`` (as in ``tvfdit cache --seed``)."""
    torch.manual_seed(seed)
    return TVFDiTPolicy(config)


def autocast_context(device: torch.device, amp_dtype: torch.dtype | None) -> Callable[[], Any]:
    """``with autocast(): ...`` in ``amp_dtype`` on ``device`` (None: a no-op, fp32)."""
    return functools.partial(
        torch.autocast, device.type, dtype=amp_dtype or torch.float32, enabled=amp_dtype is not None
    )


def split_stats(data: Any) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """The policy's normalisation statistics of the actions (and states, if any) of the training
    split's episodes of every dataset, one set over all, exact (validation episodes excluded)."""
    sc = data.sample_config
    episodes = [(part.spec.dataset, part.train_episodes) for part in data.parts]
    stats = pooled_stats(episodes, sc.action_key)
    state_stats = None
    if sc.state_key is not None:
        state_stats = policy_stats(pooled_stats(episodes, sc.state_key), sc.state_key)
    return policy_stats(stats), state_stats


def build_optimizer(
    policy: TVFDiTPolicy, cfg: TrainConfig, device: torch.device
) -> tuple[FlatParameters, torch.optim.Optimizer, EMA]:
    """One buffer for all trainable weights (the update, clipping and EMA are one kernel each),
    AdamW over it and the EMA of it."""
    flat = FlatParameters([p for p in policy.parameters() if p.requires_grad])
    optimizer = torch.optim.AdamW(
        [flat.param], lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay,
        fused=device.type in ("cpu", "cuda"),
    )  # fmt: skip
    return flat, optimizer, EMA(policy, cfg.ema_decay, flat)


class Trainer:
    """Train ``policy_config`` on ``dataset`` into ``run_dir`` (see :meth:`fit`).

    ``dataset``: one dataset (with ``prompt`` and ``cache``), or a list of
    :class:`~tvfdit.train.datasets.DatasetSpec` for one policy on several (each with its own prompt
    and cache; see :mod:`tvfdit.train.datasets`).

    ``run_dir`` must be empty or missing, unless ``resume`` (continue from its newest intact
    checkpoint, with the same settings and data) or ``overwrite`` (delete the old run first).
    ``cameras``: policy camera -> dataset key (None: the ALOHA keys, see
    :meth:`~tvfdit.data.windows.SampleConfig.from_policy`).
    """

    def __init__(
        self,
        cfg: TrainConfig,
        policy_config: PolicyConfig,
        dataset: Any | Sequence[DatasetSpec],
        run_dir: str | Path,
        *,
        prompt: str | Mapping[str, str] | None = None,
        cache: str | Path | None = "auto",
        resume: bool = False,
        overwrite: bool = False,
        cameras: Mapping[str, str] | Sequence[tuple[str, str]] | None = None,
        accelerator: Any = None,
        progress: bool = True,
        log: Any = print,
    ) -> None:
        self.cfg, self.specs = cfg, dataset_specs(dataset, prompt, cache)
        # what the checkpoint records and a resume compares: one dataset's prompt, or each one's
        self.prompt = self.specs[0].prompt if len(self.specs) == 1 else [s.prompt for s in self.specs]
        self.run_dir = Path(run_dir)
        self._set_up_processes(accelerator, log, progress)
        old_run = check_run_dir(self.run_dir, resume=resume, overwrite=overwrite)
        picked = SampleConfig.from_policy(policy_config, **({"cameras": cameras} if cameras else {}))
        check_compatible(self.specs, [k for k in (picked.action_key, picked.state_key) if k is not None])
        self.cameras = picked.cameras
        self.dataset_signature = datasets_signature([s.dataset for s in self.specs])
        start = self._resume_point(resume, policy_config)
        self.policy = self._build_policy(policy_config, start)
        self.data = build_split(self.specs, self.policy, cfg.val_fraction, cfg.seed, self.log, self.cameras)
        self.policy.trained_prompts = self.data.prompts
        if start is None:
            self.policy.set_normalization(*split_stats(self.data))
        self.policy.to(self.device).train()
        self.flat, self.optimizer, self.ema = build_optimizer(self.policy, cfg, self.device)
        self.noise = torch.Generator().manual_seed(cfg.seed * 1_000_003 + self.acc.process_index)
        self.step, self.update = 0, 0
        self.grad_norm: float | None = None
        self.run_log = RunLog(self.run_dir, self.acc.is_main_process)
        if start is not None:
            self._load(start)
        # the policy is on the device already, in the flat buffer: a second .to() (which copies even
        # between "cpu" and "cpu:0") would move the weights out of it
        self.model, self.optimizer = self.acc.prepare(
            PolicyLoss(self.policy), self.optimizer, device_placement=[False, True]
        )
        self._forward = torch.compile(self.model) if cfg.compile else self.model
        if old_run and self.acc.is_main_process:  # --overwrite: only now that this run is set up
            clear_run_dir(old_run)
        self.acc.wait_for_everyone()

    # ------------------------------------------------------------------------------------------ setup
    @property
    def checkpoint_root(self) -> Path:
        return self.run_dir / "checkpoints"

    @property
    def dataset(self) -> Any:
        """The (first) dataset."""
        return self.specs[0].dataset

    @property
    def history(self) -> list[dict[str, Any]]:
        """Every record logged by this process (train and val), oldest first."""
        return self.run_log.history

    def _set_up_processes(self, accelerator: Any, log: Any, progress: bool) -> None:
        """The accelerator, the device, the autocast context; logging and progress on the main process."""
        from accelerate import Accelerator

        # no CUDA: CPU processes (gloo) under `accelerate launch --multi_gpu` / torchrun
        self.acc = accelerator or Accelerator(cpu=not torch.cuda.is_available())
        self.log = log if self.acc.is_main_process else (lambda *a, **k: None)
        self.progress = progress and self.acc.is_main_process
        self.device = self.acc.device
        amp_dtype = resolve_dtype(self.cfg.precision, self.device, training=True)  # fp32: no autocast
        self.amp_dtype = None if amp_dtype == torch.float32 else amp_dtype
        self.autocast = autocast_context(self.device, self.amp_dtype)

    def _resume_point(self, resume: bool, policy_config: PolicyConfig) -> Path | None:
        """The checkpoint to continue from (None: a new run), once its settings match this run's."""
        start = ckpt.resume_checkpoint(self.checkpoint_root) if resume else None
        if resume and start is None:
            self.log(f"--resume: no checkpoint under {self.checkpoint_root}, starting a new run")
        if start is not None:
            check_resumable(self.run_dir, start, ckpt.read_json(start / ckpt.STATE_FILE),
                            self._settings(policy_config))  # fmt: skip
        return start

    def _build_policy(self, config: PolicyConfig, start: Path | None) -> TVFDiTPolicy:
        if start is None:
            policy = seeded_policy(config, self.cfg.seed)
            # a simulated dataset's recording settings travel with the checkpoint (its evaluation
            # renders the same cameras); of several datasets, those they share
            policy.recorded_with = shared_record_config(self.specs)
            # the robot the datasets were recorded on: `tvfdit run` refuses the policy on another one
            policy.robot = (
                training_robot([s.dataset.info for s in self.specs], [c for c, _ in self.cameras]) or {}
            )
            return policy
        policy = TVFDiTPolicy.from_pretrained(start / "policy")
        ckpt.load_trainable_state(policy, ckpt.load_tensors(start / "trainable.safetensors"))
        return policy

    def _loader(self) -> torch.utils.data.DataLoader:
        sampler = ResumableBatchSampler(
            len(self.data.train), self.cfg.batch_size, self.cfg.seed,
            self.acc.process_index, self.acc.num_processes, start=self.step,
        )  # fmt: skip
        self.sampler = sampler
        w = self.cfg.num_workers
        return torch.utils.data.DataLoader(
            self.data.train, batch_sampler=sampler, num_workers=w, persistent_workers=w > 0,
            pin_memory=self.device.type == "cuda",
        )  # fmt: skip

    # ------------------------------------------------------------------------------------------ loop
    def fit(self, stop_at: int | None = None) -> list[dict[str, Any]]:
        """Train until ``cfg.steps`` micro-batches (or ``stop_at``, to simulate a stop); returns the log."""
        from tqdm.auto import tqdm

        end = min(self.cfg.steps, stop_at) if stop_at is not None else self.cfg.steps
        self.run_log.open(self.step)
        self.log(self._summary())
        if self.step == 0 and self._val_enabled:
            self._validate()
        bar = tqdm(
            total=self.cfg.steps, initial=self.step, desc="train", unit="it", disable=not self.progress
        )
        self._run_until(end, bar)
        bar.close()
        if self.step == self.cfg.steps:
            self._finish()
        self.run_log.close()
        return self.history

    def _run_until(self, end: int, bar: Any) -> None:
        """Micro-steps until ``end``, logging the mean loss every ``log_every`` (and at ``end``)."""
        window: list[torch.Tensor] = []
        t0 = time.perf_counter()
        for batch in self._loader():
            if self.step >= end:
                break
            window.append(self._micro_step(to_device(batch, self.device)))
            self.step += 1
            bar.update(1)
            if self.step % self.cfg.log_every == 0 or self.step == end:
                self._log_train(window, time.perf_counter() - t0, bar)
                window, t0 = [], time.perf_counter()
            self._after_step()

    def _micro_step(self, batch: Mapping[str, Any]) -> torch.Tensor:
        """Forward + backward of one micro-batch; an optimizer update on every ``grad_accum``-th."""
        sync = (self.step + 1) % self.cfg.grad_accum == 0
        with nullcontext() if sync else self.acc.no_sync(self.model):
            with self.autocast():
                loss = self._forward(batch, self.noise)
            self.acc.backward(loss / self.cfg.grad_accum)
        if sync:
            self._optimizer_step()
        return loss.detach()

    def _optimizer_step(self) -> None:
        lr = lr_at(self.update, self.cfg)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        self.flat.sync_grads()
        grad_norm = self.flat.clip_grad_norm_(self.cfg.grad_clip)  # DDP has averaged the gradients
        self.optimizer.step()
        self.flat.zero_grad()
        self.ema.update(self.policy)
        self.grad_norm = float(grad_norm)
        self.update += 1

    def _after_step(self) -> None:
        at_update = self.step % self.cfg.grad_accum == 0
        if self._val_enabled and self.step % self.cfg.val_every == 0:
            self._validate()
        every = self.cfg.checkpoint_every
        if every and self.step % every == 0 and at_update and self.step < self.cfg.steps:
            self.save_checkpoint()  # the last step is saved by _finish

    def _finish(self) -> None:
        self.save_checkpoint()
        if self.acc.is_main_process:
            with self.ema.applied(self.policy):
                self.policy.save_pretrained(self.run_dir / "policy")
            self.log(f"saved the EMA policy to {self.run_dir / 'policy'}")
        self.acc.wait_for_everyone()

    # ------------------------------------------------------------------------------------------ logging
    def _summary(self) -> str:
        counts = self.policy.parameter_counts()["total"]
        return (
            f"training {self.policy.config.name} ({self.cfg.name} recipe) on {len(self.data.train)} samples "
            f"({self._episodes('train_episodes')} episodes; val {self._episodes('val_episodes')} episodes), "
            f"{self.data.mode} features, {self.acc.num_processes} process(es) on {self.device}, "
            f"precision {self.amp_dtype or 'fp32'}; {counts['trainable'] / 1e6:.2f}M trainable / "
            f"{counts['frozen'] / 1e6:.2f}M frozen; step {self.step}/{self.cfg.steps}"
        )

    def _episodes(self, field: str) -> str:
        """``12``, or per dataset ``12 (8 + 4)``."""
        counts = [len(getattr(part, field)) for part in self.data.parts]
        return str(counts[0]) if len(counts) == 1 else f"{sum(counts)} ({' + '.join(map(str, counts))})"

    def _log_train(self, window: list[torch.Tensor], seconds: float, bar: Any) -> None:
        loss = torch.stack(window).mean()
        if self.acc.num_processes > 1:
            loss = self.acc.reduce(loss, reduction="mean")
        rate = len(window) * self.cfg.batch_size * self.acc.num_processes / max(seconds, 1e-9)
        rec = {"step": self.step, "loss": float(loss), "lr": lr_at(max(self.update - 1, 0), self.cfg),
               "samples_per_s": rate}  # fmt: skip
        if self.grad_norm is not None:
            rec["grad_norm"] = self.grad_norm
        bar.set_postfix(loss=f"{rec['loss']:.4f}", lr=f"{rec['lr']:.2e}")
        self.run_log.record("train", rec)

    # ------------------------------------------------------------------------------------------ validation
    @property
    def _val_enabled(self) -> bool:
        return self.data.val is not None and self.cfg.val_every > 0

    @torch.no_grad()
    def evaluate(self, use_ema: bool) -> float:
        """Mean loss over the fixed validation subset (:func:`~tvfdit.train.validation.validation_loss`)."""
        subset = val_subset(len(self.data.val), self.cfg.val_samples)
        weights = self.ema.applied(self.policy) if use_ema else nullcontext()
        with weights:
            return validation_loss(
                self.policy, self.data.val, subset, self.cfg.batch_size, self.device, self.autocast
            )

    def _validate(self) -> None:
        if self.acc.is_main_process:  # one replica is enough: they are identical
            self.run_log.record(
                "val", {"step": self.step, "loss": self.evaluate(False), "loss_ema": self.evaluate(True)}
            )
        self.acc.wait_for_everyone()

    # ------------------------------------------------------------------------------------------ checkpoints
    def save_checkpoint(self) -> Path:
        """Write the checkpoint of the current step atomically (every process writes its RNG state)."""
        root, rank = self.checkpoint_root, self.acc.process_index
        tmp = root / f".tmp-{ckpt.step_dir_name(self.step)}"
        if self.acc.is_main_process:
            ckpt.begin_checkpoint(root, self.step)
        self.acc.wait_for_everyone()
        trainer_state.write_rng_files(tmp, rank, self.noise, self.policy)
        self.acc.wait_for_everyone()
        final = root / ckpt.step_dir_name(self.step)
        if self.acc.is_main_process:
            trainer_state.check_replicas(tmp, self.acc.num_processes, self.step)
            trainer_state.write_main_files(tmp, self.policy, self.ema, self.flat, self.optimizer)
            final = ckpt.commit_checkpoint(tmp, self._state(), self.cfg.keep_checkpoints)
        self.acc.wait_for_everyone()
        return final

    def _settings(self, policy_config: PolicyConfig) -> dict[str, Any]:
        return trainer_state.run_settings(
            self.cfg, policy_config, self.prompt, self.cameras, self.dataset_signature
        )

    def _state(self) -> dict[str, Any]:
        roots = [str(s.dataset.root) for s in self.specs]
        return {
            "step": self.step,
            "update": self.update,
            "sampler": {"seed": self.cfg.seed, "n": len(self.data.train), **self.sampler.position(self.step)},
            "world_size": self.acc.num_processes,
            "preset": self.policy.config.name,
            **self._settings(self.policy.config),
            "data_mode": self.data.mode,
            "dataset": roots[0] if len(roots) == 1 else roots,
            "last": self.history[-1] if self.history else None,
        }

    def _load(self, path: Path) -> None:
        saved = ckpt.read_json(path / ckpt.STATE_FILE)
        trainer_state.check_counts(saved, self.acc.num_processes, len(self.data.train))
        self.step, self.update = int(saved["step"]), int(saved["update"])
        trainer_state.read_files(
            path, self.acc.process_index, self.ema, self.flat, self.optimizer, self.noise
        )
        self.log(f"resumed from {path} (step {self.step}, update {self.update})")
