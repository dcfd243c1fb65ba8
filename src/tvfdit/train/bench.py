"""Training samples/s with online encoders vs. the frozen-feature cache.

Writes a small synthetic dataset to a temporary directory (or uses ``--dataset``), builds its
feature cache, then runs the real trainer in both modes: a few warm-up steps, then timed steps
(data loading, forward, backward and optimizer update included). ``tvfdit bench train`` prints it.
The SmolVLM2 baseline encodes images and prompt jointly and has no feature cache: it is timed online
only (``cached_samples_per_s`` and ``speedup`` are None).
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

_TINY = (8, 2, 24, 3, 40)
_DEFAULTS = {  # preset -> (batch, warm-up steps, timed steps, episodes, frames per episode)
    "tiny": _TINY,
    "smolvlm2-tiny": _TINY,
    "dinov3-smollm2-tiny": _TINY,
    "paper": (2, 1, 3, 2, 12),
}


def synthetic_dataset(
    root: Path, image_size: tuple[int, int], episodes: int, frames: int, seed: int = 0
) -> Path:
    """A LeRobotDataset v3 with the three ALOHA cameras (random pixels) and smooth 14-D actions."""
    import numpy as np

    from tvfdit.data.lerobot_v3_write import LeRobotV3Writer, vector_feature, video_feature
    from tvfdit.data.windows import ALOHA_CAMERAS

    rng = np.random.default_rng(seed)
    cams = [key for _, key in ALOHA_CAMERAS]
    feats: dict[str, Any] = {k: video_feature(*image_size) for k in cams}
    feats["action"] = vector_feature(14)
    with LeRobotV3Writer(root, 50, feats, robot_type="aloha", overwrite=True) as w:
        for _ in range(episodes):
            t = np.linspace(0, 1, frames, dtype=np.float32)[:, None]
            phase = rng.uniform(0, 2 * np.pi, 14).astype(np.float32)
            data: dict[str, Any] = {
                k: rng.integers(0, 256, (frames, *image_size, 3), dtype=np.uint8) for k in cams
            }
            data["action"] = np.sin(2 * np.pi * t + phase).astype(np.float32)
            w.add_episode(data, task="transfer the cube")
    return root


def measure(trainers: dict[str, Any], warmup: int, steps: int, rounds: int = 4) -> dict[str, float]:
    """Seconds per micro-batch of each trainer: the median over ``steps`` timed ones after ``warmup``
    untimed ones.

    The timed steps run in ``rounds`` alternating blocks (online, cached, online, ...), so a spell in
    which another process slows the machine falls on both modes rather than biasing their ratio; the
    median keeps single delayed steps from skewing the rate. Each timed step is the trainer's own: fetch
    the next batch from its loader, move it to the device, forward, backward and optimizer update
    (``grad_accum=1``). Logging, validation and checkpoints are not part of it.
    """
    import statistics

    from tvfdit.train.trainer import to_device

    def one(trainer: Any, batches: Any) -> float:
        t0 = time.perf_counter()
        loss = trainer._micro_step(to_device(next(batches), trainer.device))
        float(loss)  # the step is done (the CPU is synchronous; on CUDA this waits for it)
        return time.perf_counter() - t0

    loaders = {mode: iter(t._loader()) for mode, t in trainers.items()}
    for mode, t in trainers.items():
        for _ in range(warmup):
            one(t, loaders[mode])
    times: dict[str, list[float]] = {mode: [] for mode in trainers}
    rounds = max(1, min(rounds, steps))
    for r in range(rounds):
        block = steps // rounds + (r < steps % rounds)
        for mode, t in trainers.items():
            times[mode] += [one(t, loaders[mode]) for _ in range(block)]
    return {mode: statistics.median(ts) for mode, ts in times.items()}


def bench(preset: str, dataset: str | None = None, batch: int | None = None, warmup: int | None = None,
          steps: int | None = None, device: str | None = None, weights: str = "random",
          compile: bool = False, overrides: Sequence[str] = ()) -> dict[str, Any]:  # fmt: skip
    from accelerate import Accelerator

    from tvfdit.config import get_preset
    from tvfdit.data.feature_cache import build_cache
    from tvfdit.data.lerobot_v3 import LeRobotV3Dataset
    from tvfdit.data.windows import SampleConfig, TrainingSamples
    from tvfdit.hardware import resolve_device
    from tvfdit.train.config import get_train_preset
    from tvfdit.train.trainer import Trainer, seeded_policy

    d_batch, d_warm, d_steps, episodes, frames = _DEFAULTS.get(preset, _DEFAULTS["paper"])
    batch, warmup, steps = batch or d_batch, warmup or d_warm, steps or d_steps
    cfg = get_preset(preset, weights=weights).with_overrides(overrides)
    use_cpu = resolve_device(device).type == "cpu"
    # measure() drives the trainer's steps itself: no fit(), so no logging, validation or checkpoints
    recipe = get_train_preset(preset).replace(
        batch_size=batch, grad_accum=1, val_fraction=0.0, checkpoint_every=0, num_workers=0, warmup=0,
        compile=compile,
    )  # fmt: skip
    quiet = lambda *a, **k: None  # noqa: E731
    with tempfile.TemporaryDirectory(prefix="tvfdit-bench-") as tmp:
        root = (
            Path(dataset)
            if dataset
            else synthetic_dataset(Path(tmp) / "ds", cfg.image_size, episodes, frames)
        )
        ds = LeRobotV3Dataset(root)
        acc = Accelerator(cpu=use_cpu)
        policy = seeded_policy(cfg, recipe.seed).to(acc.device)
        out: dict[str, Any] = {"preset": preset, "weights": weights, "device": str(acc.device), "batch_size": batch,
                               "compile": compile, "overrides": list(overrides), "timed_steps": steps,
                               "cache_build_s": None, "cache_frames_per_s": None}  # fmt: skip
        cached = cfg.encoder.per_frame_features  # SmolVLM2 has no per-frame features to cache
        if cached:
            samples = TrainingSamples(ds, SampleConfig.from_policy(cfg), load_images=False)
            t0 = time.perf_counter()
            build_cache(samples, policy.encoders, cfg, Path(tmp) / "cache", progress=False, log=quiet)
            out["cache_build_s"] = cache_s = time.perf_counter() - t0
            out["cache_frames_per_s"] = ds.num_frames * len(cfg.cameras) / cache_s
        del policy

        def trainer(mode: str, cache: Path | None) -> Trainer:
            run_dir = Path(tmp) / f"run-{mode}"
            return Trainer(recipe, cfg, ds, run_dir, cache=cache, accelerator=acc, progress=False, log=quiet)

        trainers = {"online": trainer("online", None)}
        if cached:
            trainers["cached"] = trainer("cached", Path(tmp) / "cache")
        out["cached_samples_per_s"] = None
        for mode, seconds in measure(trainers, warmup, steps).items():
            out[f"{mode}_samples_per_s"] = batch / seconds
        del trainers
        ds.close()
    out["speedup"] = out["cached_samples_per_s"] / out["online_samples_per_s"] if cached else None
    return out
