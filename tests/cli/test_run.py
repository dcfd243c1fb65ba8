"""``tvfdit run`` end to end (short runs, fake or recorded actions)."""

import json

import numpy as np

from tvfdit.cli import main
from tvfdit.runtime.robot import Episode, aloha_description


def episode(n=40, image_size=(224, 224)) -> Episode:
    d = aloha_description(image_size=image_size)
    home = np.asarray(d.home, np.float32)
    actions = home + 0.002 * np.arange(n, dtype=np.float32)[:, None]  # a slow drift from home
    images = {c: np.zeros((n, *image_size, 3), np.uint8) for c in d.cameras}
    return Episode(actions, images)


def test_run_playback_on_the_sim(tmp_path, capsys):
    episode().save(tmp_path / "ep.npz")
    argv = ["run", "--robot", "sim", "--playback", str(tmp_path / "ep.npz"), "--seconds", "0.5", "--json"]
    assert main(argv) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert "stand-in" in lines[0]
    out = json.loads(lines[-1])
    assert out["ticks"] >= 10 and out["sources"].get("chunk", 0) > 0 and out["watchdog_trips"] == 0


def test_run_replay_robot_with_its_own_actions_reproduces_them(tmp_path, capsys):
    episode(image_size=(32, 32)).save(tmp_path / "ep.npz")
    ep = str(tmp_path / "ep.npz")
    assert main(["run", "--robot", "replay", "--episode", ep, "--playback", ep, "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["ticks"] == 40  # the episode's length at 50 Hz
    assert out["mean_abs_deviation_from_recording"] < 0.01  # held first ticks, then the recording itself


def test_run_with_the_model_behind_a_server(capsys):
    from tvfdit.runtime.fakes import FakeModel
    from tvfdit.runtime.server import PolicyServer, ServerConfig, ServerThread
    from tvfdit.runtime.spec import PolicySpec

    spec = PolicySpec(image_size=(32, 32))
    server = PolicyServer(FakeModel(spec, latency_s=0.01), spec, ServerConfig(port=0, token="t"))
    with ServerThread(server) as running:
        argv = [
            "run",
            "--robot",
            "sim",
            "--server",
            running.uri,
            "--token",
            "t",
            "--seconds",
            "0.5",
            "--json",
        ]
        assert main(argv) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["ticks"] >= 10 and out["sources"].get("chunk", 0) > 0


def _stalling_server():
    """A server whose model answers once, then takes 2.5 s a chunk (5x the robot's watchdog)."""
    from tvfdit.runtime.fakes import FakeModel
    from tvfdit.runtime.server import PolicyServer, ServerConfig, ServerThread
    from tvfdit.runtime.spec import PolicySpec

    spec = PolicySpec(image_size=(32, 32))
    model = FakeModel(spec, latency_s=lambda i, tick: 0.0 if i == 0 else 2.5)
    return ServerThread(PolicyServer(model, spec, ServerConfig(port=0)))


def test_run_that_mostly_held_exits_non_zero_with_a_summary(capsys):
    """The model answers once, then stalls: the watchdog holds most of the run, which is no success."""
    with _stalling_server() as running:
        argv = ["run", "--robot", "sim", "--server", running.uri, "--seconds", "2.0"]
        assert main(argv) == 1
    captured = capsys.readouterr()
    assert "watchdog trips 1" in captured.out  # the summary is printed
    assert "error: the watchdog held the robot for" in captured.err
    assert "no new action chunk" in captured.err and "--max-watchdog-share 0.1" in captured.err
    with _stalling_server() as running:
        argv = [
            "run",
            "--robot",
            "sim",
            "--server",
            running.uri,
            "--seconds",
            "2.0",
            "--max-watchdog-share",
            "1",
        ]
        assert main(argv) == 0  # the user allowed it


def test_run_rtc_behind_a_server_sends_the_previous_chunk(capsys):
    from tvfdit.runtime.fakes import FakeModel
    from tvfdit.runtime.server import PolicyServer, ServerConfig, ServerThread
    from tvfdit.runtime.spec import PolicySpec

    spec = PolicySpec(image_size=(32, 32))
    model, seen = FakeModel(spec, latency_s=0.05), []

    def infer(obs):
        seen.append(obs)
        return model(obs)

    with ServerThread(PolicyServer(infer, spec, ServerConfig(port=0))) as running:
        argv = [
            "run",
            "--robot",
            "sim",
            "--server",
            running.uri,
            "--ensemble",
            "rtc",
            "--seconds",
            "0.6",
            "--json",
        ]
        assert main(argv) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["delay_ticks"] >= 1  # measured: each 50 ms chunk arrives a few 20 ms ticks late
    assert "previous_actions" not in seen[0] and any("previous_actions" in o for o in seen[1:])
