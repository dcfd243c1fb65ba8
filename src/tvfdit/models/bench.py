"""Chunk latency, memory and achieved throughput, plain vs optimised path.

The scenario is a running control loop: every chunk sees one new frame per camera and the two older
frames of its T = 3 history again. The plain path re-encodes all T x C images, recomputes the text
features and the cross-attention keys/values at every denoising step, in fp32. The optimised path is
:class:`~tvfdit.models.inference.InferenceEngine` with its defaults (``tvfdit bench inference``).
"""

from __future__ import annotations

import resource


def _observations(cfg, n: int, device):
    """``n`` consecutive control steps: (observation, frame_ids), one new frame per camera each."""
    import torch

    g = torch.Generator().manual_seed(0)
    h, w = cfg.image_size
    span = (cfg.n_frames - 1) * cfg.frame_stride
    frames = {
        c: torch.randint(0, 256, (n + span, 3, h, w), generator=g, dtype=torch.uint8) for c in cfg.cameras
    }
    for k in range(n):
        ids = [k + i * cfg.frame_stride for i in range(cfg.n_frames)]
        images = {c: frames[c][ids][None].to(device) for c in cfg.cameras}
        yield {"images": images, "prompt": "take the tube with the left hand and scrub it"}, ids


def _percentiles(xs: list[float]) -> dict[str, float]:
    import numpy as np

    a = np.asarray(xs) * 1e3
    return {
        "p50_ms": float(np.percentile(a, 50)),
        "p95_ms": float(np.percentile(a, 95)),
        "p99_ms": float(np.percentile(a, 99)),
    }


def _measure(engine, cfg, device, iters: int, warmup: int, use_ids: bool, prefix=None) -> dict:
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    timings: dict[str, list[float]] = {"total": [], "encoders": [], "adapter": [], "denoise": []}
    stream = _observations(cfg, warmup + iters + 1, device)
    gen = torch.Generator().manual_seed(0)
    for i, (obs, ids) in enumerate(stream):
        if i == warmup + iters and prefix is not None:
            # FlopCounterMode's backward hooks refuse torch.autograd.grad, which the guided step runs
            flops = None
            break
        if i == warmup + iters:  # one more chunk, counted for FLOPs (same work as a timed chunk)
            with FlopCounterMode(display=False) as counter:
                engine.sample_actions(obs, gen, frame_ids=ids if use_ids else None, prefix=prefix)
            flops = counter.get_total_flops()
            break
        engine.sample_actions(obs, gen, frame_ids=ids if use_ids else None, prefix=prefix)
        if i >= warmup:
            for k in timings:
                timings[k].append(engine.last_timings[k])
    out = {"latency": _percentiles(timings["total"])}
    out["breakdown_p50_ms"] = {k: _percentiles(v)["p50_ms"] for k, v in timings.items() if k != "total"}
    if flops is not None:
        out["flops"] = int(flops)
        out["achieved_gflops"] = flops / (out["latency"]["p50_ms"] / 1e3) / 1e9
    out["max_ms"] = max(timings["total"]) * 1e3
    return out


def _rss_peak_bytes() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux: KiB


def bench_inference(
    preset: str = "paper", device: str = "auto", weights: str = "random", iters: int = 10, warmup: int = 2,
    dtype: str = "auto", compile: bool = False, cuda_graphs: bool = False, skip_plain: bool = False,
    rtc: bool = False,
) -> dict:  # fmt: skip
    """The report of ``tvfdit bench inference``: the machine's matmul rates, then ``iters`` timed chunks
    (after ``warmup`` untimed ones) of the plain path (unless ``skip_plain``) and the optimised one.

    ``rtc``: also the optimised path continuing a previous chunk (real-time chunking: a guided step,
    one vector-Jacobian product, per Euler step), as ``rtc``, and ``rtc_latency_ratio`` (p50, rtc over
    the optimised path). The prefix is the previous chunk's last H - 5 actions with a delay of 5 ticks
    (the cost does not depend on either: every step is guided)."""
    import numpy as np
    import torch

    from tvfdit.config import get_preset
    from tvfdit.hardware import cpu_has_bf16_matmul, matmul_gflops, resolve_device
    from tvfdit.models import TVFDiTPolicy
    from tvfdit.models.inference import PLAIN, InferenceEngine, InferenceOptions

    device = resolve_device(device)
    cfg = get_preset(preset, weights=weights)
    result: dict = {"preset": preset, "device": str(device), "weights": weights}
    result["device_name"] = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
    result["threads"] = torch.get_num_threads()
    result["cpu_bf16_matmul"] = cpu_has_bf16_matmul()
    mm = {name: matmul_gflops(device, dt) for name, dt in (("fp32", torch.float32), ("bf16", torch.bfloat16))}
    result["matmul_gflops"] = {name: rate for name, (rate, _) in mm.items()}
    result["matmul_size"] = {name: size for name, (_, size) in mm.items()}
    rss0 = _rss_peak_bytes()
    torch.manual_seed(0)
    policy = TVFDiTPolicy(cfg).to(device).eval()
    policy.set_normalization({"min": -np.ones(cfg.action_dim), "max": np.ones(cfg.action_dim)})
    counts = policy.parameter_counts()
    result["parameters"] = counts["total"]["total"]
    text = counts.get("siglip2_text", counts.get("smollm2", {"total": 0}))["total"]
    result["deployment_parameters"] = counts["total"]["total"] - text  # without the text tower
    result["deployment_weight_bytes_bf16"] = 2 * result["deployment_parameters"]

    if not skip_plain:
        plain = InferenceEngine(policy, PLAIN)
        result["plain"] = _measure(plain, cfg, device, iters, warmup, use_ids=False)
        result["plain"]["dtype"] = "fp32"
        result["plain"]["weight_bytes"] = sum(p.numel() * p.element_size() for p in policy.parameters())
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    options = InferenceOptions(dtype=dtype, compile=compile, cuda_graphs=cuda_graphs)
    fast = InferenceEngine(policy, options)
    result["optimised"] = _measure(fast, cfg, device, iters, warmup, use_ids=True)
    result["optimised"]["dtype"] = str(fast.dtype).replace("torch.", "")
    result["optimised"]["weight_bytes"] = sum(p.numel() * p.element_size() for p in policy.parameters())
    if rtc:
        from tvfdit.flow import ChunkPrefix

        fast.reset()
        d = min(5, cfg.chunk_size - 1)
        prev = torch.zeros(1, cfg.chunk_size - d, cfg.action_dim, device=device)
        result["rtc"] = _measure(fast, cfg, device, iters, warmup, use_ids=True, prefix=ChunkPrefix(prev, d))
        result["rtc"]["dtype"] = result["optimised"]["dtype"]
        result["rtc"]["weight_bytes"] = result["optimised"]["weight_bytes"]
        result["rtc_latency_ratio"] = (
            result["rtc"]["latency"]["p50_ms"] / result["optimised"]["latency"]["p50_ms"]
        )
    key = "bf16" if fast.dtype == torch.bfloat16 else "fp32"
    for name in ("plain", "optimised"):
        if name in result:
            ref = result["matmul_gflops"]["fp32" if name == "plain" else key]
            result[name]["throughput_vs_matmul"] = result[name]["achieved_gflops"] / ref
    if "plain" in result:
        result["latency_ratio_p50"] = (
            result["optimised"]["latency"]["p50_ms"] / result["plain"]["latency"]["p50_ms"]
        )
    if device.type == "cuda":
        result["peak_memory_bytes"] = torch.cuda.max_memory_allocated(device)
    else:
        result["peak_memory_bytes"] = _rss_peak_bytes() - rss0  # resident-set growth over the whole run
    return result
