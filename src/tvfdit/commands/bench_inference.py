"""``tvfdit bench inference``: chunk latency, memory and achieved throughput, plain vs optimised path.

The scenario is a running control loop: every chunk sees one new frame per camera and the two older
frames of its T = 3 history again. The plain path re-encodes all T x C images, recomputes the text
features and the cross-attention keys/values at every denoising step, in fp32. The optimised path is
:class:`~tvfdit.models.inference.InferenceEngine` with its defaults.
"""

from __future__ import annotations

import argparse
import json
import resource
import time


def register_bench(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "inference", help="chunk latency, memory and throughput of the plain and optimised paths"
    )
    p.add_argument("--preset", default="paper")
    p.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N")
    p.add_argument("--weights", default="random", choices=["random", "pretrained"])
    p.add_argument("--iters", type=int, default=10, help="timed chunks per path")
    p.add_argument("--warmup", type=int, default=2, help="untimed chunks per path")
    p.add_argument("--dtype", default="auto", choices=["auto", "fp32", "bf16", "fp16"], help="optimised path")
    p.add_argument(
        "--compile",
        action="store_true",
        help="torch.compile vision towers, adapter and action expert (optimised path; CPU: with freezing)",
    )
    p.add_argument("--cuda-graphs", action="store_true", help="CUDA graphs for the denoising loop")
    p.add_argument("--skip-plain", action="store_true", help="only the optimised path")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


MATMUL_BUDGET_S = 20.0  # seconds one dtype's matmul measurement may take (about)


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
    import torch

    budget = MATMUL_BUDGET_S if budget_s is None else budget_s
    calls = 3 + reps * trials

    def operands(m: int) -> tuple[torch.Tensor, torch.Tensor]:
        return torch.randn(m, m, device=device).to(dtype), torch.randn(m, m, device=device).to(dtype)

    def timed(a: torch.Tensor, b: torch.Tensor, count: int) -> float:
        _sync(device)
        start = time.perf_counter()
        for _ in range(count):
            a @ b
        _sync(device)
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


def _sync(device) -> None:
    import torch

    if torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)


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


def _measure(engine, cfg, device, iters: int, warmup: int, use_ids: bool) -> dict:
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    timings: dict[str, list[float]] = {"total": [], "encoders": [], "adapter": [], "denoise": []}
    stream = _observations(cfg, warmup + iters + 1, device)
    gen = torch.Generator().manual_seed(0)
    for i, (obs, ids) in enumerate(stream):
        if i == warmup + iters:  # one more chunk, counted for FLOPs (same work as a timed chunk)
            with FlopCounterMode(display=False) as counter:
                engine.sample_actions(obs, gen, frame_ids=ids if use_ids else None)
            flops = counter.get_total_flops()
            break
        engine.sample_actions(obs, gen, frame_ids=ids if use_ids else None)
        if i >= warmup:
            for k in timings:
                timings[k].append(engine.last_timings[k])
    out = {"latency": _percentiles(timings["total"]), "flops": int(flops)}
    out["breakdown_p50_ms"] = {k: _percentiles(v)["p50_ms"] for k, v in timings.items() if k != "total"}
    out["achieved_gflops"] = flops / (out["latency"]["p50_ms"] / 1e3) / 1e9
    out["max_ms"] = max(timings["total"]) * 1e3
    return out


def _rss_peak_bytes() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux: KiB


def bench(args: argparse.Namespace) -> dict:
    import numpy as np
    import torch

    from tvfdit.config import get_preset
    from tvfdit.models import TVFDiTPolicy
    from tvfdit.models.inference import PLAIN, InferenceEngine, InferenceOptions, cpu_has_bf16_matmul

    device = torch.device(args.device)
    cfg = get_preset(args.preset, weights=args.weights)
    result: dict = {"preset": args.preset, "device": str(device), "weights": args.weights}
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

    if not args.skip_plain:
        plain = InferenceEngine(policy, PLAIN)
        result["plain"] = _measure(plain, cfg, device, args.iters, args.warmup, use_ids=False)
        result["plain"]["dtype"] = "fp32"
        result["plain"]["weight_bytes"] = sum(p.numel() * p.element_size() for p in policy.parameters())
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    options = InferenceOptions(dtype=args.dtype, compile=args.compile, cuda_graphs=args.cuda_graphs)
    fast = InferenceEngine(policy, options)
    result["optimised"] = _measure(fast, cfg, device, args.iters, args.warmup, use_ids=True)
    result["optimised"]["dtype"] = str(fast.dtype).replace("torch.", "")
    result["optimised"]["weight_bytes"] = sum(p.numel() * p.element_size() for p in policy.parameters())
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


def _print(r: dict) -> None:
    gib = 2**30
    print(
        f"tvfdit bench inference  preset={r['preset']}  device={r['device']} ({r['device_name']}, {r['threads']} threads)"
    )
    m, n = r["matmul_gflops"], r["matmul_size"]
    print(
        f"matmul: fp32 {m['fp32']:.0f} GFLOP/s ({n['fp32']}x{n['fp32']}), bf16 {m['bf16']:.0f} GFLOP/s "
        f"({n['bf16']}x{n['bf16']}; bf16 matrix units: {r['cpu_bf16_matmul']})"
    )
    print(f"parameters {r['parameters'] / 1e6:.1f}M; deployment (no text tower) {r['deployment_parameters'] / 1e6:.1f}M "
          f"= {r['deployment_weight_bytes_bf16'] / gib:.2f} GiB in bf16")  # fmt: skip
    print(f"{'path':<10}{'dtype':>9}{'p50 ms':>9}{'p95 ms':>9}{'p99 ms':>9}{'enc ms':>9}{'adapt ms':>9}{'denoise':>9}"
          f"{'GFLOP':>8}{'GFLOP/s':>9}{'vs mm':>7}{'weights':>9}")  # fmt: skip
    for name in ("plain", "optimised"):
        if name not in r:
            continue
        x, b = r[name], r[name]["breakdown_p50_ms"]
        lat = x["latency"]
        print(f"{name:<10}{x['dtype']:>9}{lat['p50_ms']:>9.1f}{lat['p95_ms']:>9.1f}{lat['p99_ms']:>9.1f}"
              f"{b['encoders']:>9.1f}{b['adapter']:>9.1f}{b['denoise']:>9.1f}{x['flops'] / 1e9:>8.1f}"
              f"{x['achieved_gflops']:>9.0f}{x['throughput_vs_matmul']:>7.0%}{x['weight_bytes'] / gib:>8.2f}G")  # fmt: skip
    if "latency_ratio_p50" in r:
        print(f"optimised / plain latency (p50): {r['latency_ratio_p50']:.2f}")
    print(f"peak memory: {r['peak_memory_bytes'] / gib:.2f} GiB")


def run(args: argparse.Namespace) -> int:
    result = bench(args)
    if args.json:
        print(json.dumps(result))
    else:
        _print(result)
    return 0
