"""What the machine can do: bf16 matrix units, the dtype a name means on a device, the CPU's name,
the matmul rate. The bottom floor: it imports nothing of tvfdit but :mod:`tvfdit.config`'s error."""

from __future__ import annotations

import contextlib
import platform
import time
from pathlib import Path

import torch

DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}
MATMUL_BUDGET_S = 20.0  # seconds one dtype's matmul measurement may take (about)


def resolve_device(name: str | torch.device | None = "auto") -> torch.device:
    """The device ``name`` means: ``auto`` (or None) is CUDA when a CUDA device is visible, else the CPU;
    any other name is taken as it is. :class:`~tvfdit.config.ConfigError` naming ``--device`` and the fix
    for a name torch does not know, or CUDA asked for where there is none."""
    from tvfdit.config import ConfigError

    if name is None or name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError) as err:
        raise ConfigError(f"--device {name!r} is not a torch device; use auto, cpu, cuda or cuda:N") from err
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(
            f"--device {name} asks for CUDA, but no CUDA device is visible; use --device cpu or auto"
        )
    return device


def cpu_has_bf16_matmul() -> bool:
    """True when this CPU multiplies bf16 matrices in hardware (AMX or AVX512-BF16)."""
    cpu = torch.cpu
    checks = ("_is_amx_tile_supported", "_is_avx512_bf16_supported")
    return any(getattr(cpu, name, lambda: False)() for name in checks)


def resolve_dtype(name: str, device: torch.device, training: bool = False) -> torch.dtype:
    """The dtype ``name`` (``auto``, ``fp32``, ``bf16``, ``fp16``) means on ``device``.

    ``auto``: bf16 on CUDA; on a CPU with bf16 matrix units bf16 for inference and fp32 for training
    (the trainer's autocast); fp32 otherwise. ``training``: bf16 on a CPU without bf16 matrix units
    would be slower than fp32 and raises :class:`~tvfdit.config.ConfigError` (inference warns instead,
    :class:`~tvfdit.models.inference.InferenceEngine`).
    """
    device = torch.device(device)
    if name == "auto":
        fast_cpu = device.type == "cpu" and not training and cpu_has_bf16_matmul()
        return torch.bfloat16 if device.type == "cuda" or fast_cpu else torch.float32
    dtype = DTYPES[name]
    if training and dtype == torch.bfloat16 and device.type == "cpu" and not cpu_has_bf16_matmul():
        from tvfdit.config import ConfigError

        raise ConfigError(
            "precision=bf16 on a CPU without native bf16 (AMX / AVX512-BF16) would be slower than fp32; "
            "use --precision fp32"
        )
    return dtype


def cpu_name() -> str:
    """The CPU's model name (``/proc/cpuinfo`` on Linux, else what :mod:`platform` knows)."""
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()


def synchronize(device: torch.device | str) -> None:
    """Wait for the work queued on ``device`` (CUDA); nothing to wait for elsewhere."""
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)


def matmul_gflops(
    device, dtype, n: int = 2048, reps: int = 10, trials: int = 5, budget_s: float | None = None
) -> tuple[float, int]:
    """``(GFLOP/s, size)``: the best of ``trials`` timings of ``reps`` size x size matmuls, the
    machine's peak rather than its average under whatever else runs (a lower peak would flatter the
    achieved fraction).

    ``size`` is ``n`` unless a 512 x 512 probe predicts that the measurement would take longer than
    ``budget_s`` (default :data:`MATMUL_BUDGET_S`); then it halves until it fits, down to 256. A CPU
    without bf16 matrix units runs bf16 matmuls at about 1 GFLOP/s (an AVX2 EPYC: 1.4), where 63 of
    them at 2048 would take 13 minutes.
    """
    budget = MATMUL_BUDGET_S if budget_s is None else budget_s
    calls = 3 + reps * trials

    def operands(m: int) -> tuple[torch.Tensor, torch.Tensor]:
        return torch.randn(m, m, device=device).to(dtype), torch.randn(m, m, device=device).to(dtype)

    def timed(a: torch.Tensor, b: torch.Tensor, count: int) -> float:
        synchronize(device)
        start = time.perf_counter()
        for _ in range(count):
            a @ b
        synchronize(device)
        return time.perf_counter() - start

    probe = min(n, 512)
    a, b = operands(probe)
    timed(a, b, 1)  # first call: library set-up
    per_flop = timed(a, b, 1) / (2 * probe**3)
    while n > 256 and calls * 2 * n**3 * per_flop > budget:
        n //= 2
    if n != probe:
        a, b = operands(n)
    timed(a, b, 3)
    best = max(2 * n**3 * reps / timed(a, b, reps) / 1e9 for _ in range(trials))
    return best, n
