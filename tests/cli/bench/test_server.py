"""``tvfdit bench server``: the robot's round trip beside flooding clients (short runs)."""

import json

from tvfdit.cli import main


def test_bench_server_reports_the_robots_round_trip_beside_flooders(capsys):
    argv = ["bench", "server", "--flooders", "0,3", "--max-connections", "2", "--seconds", "0.6",
            "--image-size", "32", "--service-ms", "5", "--json"]  # fmt: skip
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert [r["flooders"] for r in out["runs"]] == [0, 3] and out["request_mib"] > 0
    quiet, flooded = out["runs"]
    assert quiet["server"]["refused"] == 0 and quiet["flood"] == {}
    assert flooded["flood"]["connected"] == 2 and flooded["server"]["refused"] == 1  # beyond the cap
    assert flooded["flood"]["requests"] > 10  # they did flood
    for r in out["runs"]:
        robot = r["robot"]
        assert robot["priority"] and robot["requests"] >= 20 and robot["errors"] == {}
        assert 5 <= robot["rtt_ms"]["p50"] <= robot["rtt_ms"]["p99"] < 500 and robot["over_watchdog"] == 0
