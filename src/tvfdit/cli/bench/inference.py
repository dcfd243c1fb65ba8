"""``tvfdit bench inference``: chunk latency, memory and achieved throughput, plain vs optimised path
(:mod:`tvfdit.models.bench`)."""

from __future__ import annotations

import argparse
import json

from tvfdit.cli.options import DTYPES, add_device_arg


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "inference", help="chunk latency, memory and throughput of the plain and optimised paths"
    )
    p.add_argument("--preset", default="paper")
    add_device_arg(p)
    p.add_argument("--weights", default="random", choices=["random", "pretrained"])
    p.add_argument("--iters", type=int, default=10, help="timed chunks per path")
    p.add_argument("--warmup", type=int, default=2, help="untimed chunks per path")
    p.add_argument("--dtype", default="auto", choices=list(DTYPES), help="optimised path")
    p.add_argument(
        "--compile",
        action="store_true",
        help="torch.compile vision towers, adapter and action expert (optimised path; CPU: with freezing)",
    )
    p.add_argument("--cuda-graphs", action="store_true", help="CUDA graphs for the denoising loop")
    p.add_argument("--skip-plain", action="store_true", help="only the optimised path")
    p.add_argument(
        "--rtc",
        action="store_true",
        help="also the optimised path with real-time chunking (a guided continuation of the previous "
        "chunk) and rtc_latency_ratio",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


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
    for name in ("plain", "optimised", "rtc"):
        if name not in r:
            continue
        x, b = r[name], r[name]["breakdown_p50_ms"]
        lat = x["latency"]
        if "flops" not in x:  # the guided path's FLOPs are not counted (see tvfdit.models.bench)
            print(f"{name:<10}{x['dtype']:>9}{lat['p50_ms']:>9.1f}{lat['p95_ms']:>9.1f}{lat['p99_ms']:>9.1f}"
                  f"{b['encoders']:>9.1f}{b['adapter']:>9.1f}{b['denoise']:>9.1f}")  # fmt: skip
            continue
        print(f"{name:<10}{x['dtype']:>9}{lat['p50_ms']:>9.1f}{lat['p95_ms']:>9.1f}{lat['p99_ms']:>9.1f}"
              f"{b['encoders']:>9.1f}{b['adapter']:>9.1f}{b['denoise']:>9.1f}{x['flops'] / 1e9:>8.1f}"
              f"{x['achieved_gflops']:>9.0f}{x['throughput_vs_matmul']:>7.0%}{x['weight_bytes'] / gib:>8.2f}G")  # fmt: skip
    if "latency_ratio_p50" in r:
        print(f"optimised / plain latency (p50): {r['latency_ratio_p50']:.2f}")
    if "rtc_latency_ratio" in r:
        print(f"rtc / optimised latency (p50): {r['rtc_latency_ratio']:.2f} (goal <= 1.5)")
    print(f"peak memory: {r['peak_memory_bytes'] / gib:.2f} GiB")


def run(args: argparse.Namespace) -> int:
    from tvfdit.models.bench import bench_inference

    result = bench_inference(
        args.preset, args.device, args.weights, args.iters, args.warmup, args.dtype, args.compile,
        args.cuda_graphs, args.skip_plain, args.rtc,
    )  # fmt: skip
    if args.json:
        print(json.dumps(result))
    else:
        _print(result)
    return 0
