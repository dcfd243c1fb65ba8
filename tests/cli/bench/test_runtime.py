"""``tvfdit bench runtime``: the control loop's and the server's figures (short runs)."""

import json

from tvfdit.cli import main


def test_bench_runtime_prints_loop_and_server_numbers(capsys):
    argv = ["bench", "runtime", "--seconds", "0.4", "--round-trips", "5", "--image-size", "32", "--json"]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    loop, server = out["loop"], out["server"]
    assert loop["ticks"] >= 10 and loop["model_latency_ms"] == 60 and loop["chunks"] >= 1
    assert set(loop["period_error_ms"]) == {"p50", "p99", "max"}
    assert server["round_trips"] == 5 and server["request_bytes"] > 3 * 3 * 32 * 32 * 3
    assert server["overhead_ms"]["p50"] > 0 and server["rtt_ms"]["p50"] >= server["overhead_ms"]["p50"]


def test_bench_runtime_text_output(capsys):
    assert main(["bench", "runtime", "--seconds", "0.2", "--round-trips", "3", "--image-size", "32"]) == 0
    text = capsys.readouterr().out
    assert "period error" in text and "(target p99 <= 2 ms)" in text and "overhead" in text
