"""``tvfdit bench inference``: the report's fields, and the matmul sizes it names."""

import json
import re

import pytest

from tvfdit import hardware
from tvfdit.cli import main

# the matmul measurement's budget: tests/test_hardware.py


def test_bench_inference_tiny_json(capsys, monkeypatch):
    monkeypatch.setattr(hardware, "MATMUL_BUDGET_S", 0.5)
    argv = ["bench", "inference", "--preset", "tiny", "--device", "cpu", "--iters", "2", "--warmup", "1", "--json"]  # fmt: skip
    assert main(argv) == 0
    r = json.loads(capsys.readouterr().out)
    assert set(r["matmul_gflops"]) == set(r["matmul_size"]) == {"fp32", "bf16"}
    assert all(256 <= n <= 2048 for n in r["matmul_size"].values())
    assert r["deployment_parameters"] < r["parameters"]  # the text tower is left out
    assert r["deployment_weight_bytes_bf16"] == 2 * r["deployment_parameters"]
    for path in ("plain", "optimised"):
        x = r[path]
        lat = x["latency"]
        assert 0 < lat["p50_ms"] <= lat["p95_ms"] <= lat["p99_ms"]
        assert set(x["breakdown_p50_ms"]) >= {"encoders", "adapter", "denoise"}
        assert x["flops"] > 0 and x["throughput_vs_matmul"] > 0
    # the optimised path encodes one new frame per camera, the plain one every frame of the window
    assert r["optimised"]["flops"] < r["plain"]["flops"]
    assert r["latency_ratio_p50"] == pytest.approx(
        r["optimised"]["latency"]["p50_ms"] / r["plain"]["latency"]["p50_ms"]
    )


def test_bench_inference_text_names_the_matmul_sizes(capsys, monkeypatch):
    monkeypatch.setattr(hardware, "MATMUL_BUDGET_S", 0.5)
    argv = ["bench", "inference", "--preset", "tiny", "--device", "cpu", "--iters", "1", "--warmup", "0",
            "--skip-plain"]  # fmt: skip
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert re.search(r"matmul: fp32 \d+ GFLOP/s \((\d+)x\1\), bf16 \d+ GFLOP/s \((\d+)x\2;", out), out
    assert "optimised" in out and "plain " not in out


def test_bench_inference_rtc_reports_the_guided_path_and_its_ratio(capsys, monkeypatch):
    monkeypatch.setattr(hardware, "MATMUL_BUDGET_S", 0.5)
    argv = ["bench", "inference", "--preset", "tiny", "--device", "cpu", "--iters", "1", "--warmup", "0",
            "--skip-plain", "--rtc", "--json"]  # fmt: skip
    assert main(argv) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["rtc"]["latency"]["p50_ms"] > 0 and r["rtc"]["breakdown_p50_ms"]["denoise"] > 0
    assert "flops" not in r["rtc"]  # FlopCounterMode cannot follow torch.autograd.grad
    assert r["rtc_latency_ratio"] == pytest.approx(
        r["rtc"]["latency"]["p50_ms"] / r["optimised"]["latency"]["p50_ms"]
    )
