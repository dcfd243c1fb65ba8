"""``tvfdit run --robot cobotmagic-emulated``: the 50 Hz loop drives the emulated followers from a
policy behind ``tvfdit serve``; ``--robot cobotmagic`` without hardware fails with the fix."""

import dataclasses
import json

import numpy as np
import pytest

from tvfdit.cli import main
from tvfdit.robots.cobotmagic.config import EXAMPLE, load_config


def test_run_drives_the_emulated_arms_from_a_served_policy(capsys, monkeypatch):
    from tvfdit.robots.cobotmagic import emulator
    from tvfdit.runtime.fakes import FakeModel
    from tvfdit.runtime.server import PolicyServer, ServerConfig, ServerThread
    from tvfdit.runtime.spec import PolicySpec

    built = []
    factory = emulator.emulated_cobotmagic

    def keep(*args, **kw):  # the robot the command builds, to look at its emulators afterwards
        config = dataclasses.replace(args[0], feedback_timeout_s=0.5)  # a 2-core machine shared with others
        built.append(factory(config, *args[1:], start=config.home, rate_hz=100.0, **kw))
        return built[-1]

    monkeypatch.setattr(emulator, "emulated_cobotmagic", keep)
    home = np.asarray(load_config(EXAMPLE).home, np.float32)
    spec = PolicySpec(image_size=(32, 32), action_dim=14)
    model = FakeModel(spec, latency_s=0.01, encode_ticks=False, home=home)  # a 0.1 rad sine around home
    with ServerThread(PolicyServer(model, spec, ServerConfig(port=0))) as running:
        argv = [
            "run",
            "--robot",
            "cobotmagic-emulated",
            "--server",
            running.uri,
            "--seconds",
            "1.0",
            "--json",
        ]
        assert main(argv) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    # a 2-core machine shared with other jobs can make the loop skip slots: not all 50 ticks run
    assert out["ticks"] >= 20 and out["sources"].get("chunk", 0) > 10 and out["observe_errors"] == 0
    assert set(built[0].emulators) == {"left_follower", "right_follower"}  # as on the robot: no leaders
    emu = built[0].emulators["left_follower"]
    joint1 = [c.values[0] for c in emu.commands if c.can_id == 0x155]
    assert len(joint1) >= 20  # one joint frame per tick
    moved = np.abs(np.asarray(joint1) - round(float(home[0]) * 180000 / np.pi)).max()
    assert 1000 < moved < 6000  # the policy's 0.1 rad (5730 mdeg) sine reached the arm


def test_run_on_the_robot_without_its_can_port_says_how_to_bring_it_up(tmp_path, capsys):
    from tvfdit.runtime.robot import Episode

    text = EXAMPLE.read_text().replace('"can_left"', '"tvfdit_nocan"')
    (tmp_path / "robot.toml").write_text(text)
    actions = np.zeros((5, 14), np.float32)
    Episode(actions, {c: np.zeros((5, 32, 32, 3), np.uint8) for c in ("top",)}).save(tmp_path / "ep.npz")
    argv = [
        "run",
        "--robot",
        "cobotmagic",
        "--config",
        str(tmp_path / "robot.toml"),
        "--playback",
        str(tmp_path / "ep.npz"),
    ]
    with pytest.raises(SystemExit) as err:
        main(argv)
    assert "'tvfdit_nocan' does not exist" in str(err.value) and "ip link set tvfdit_nocan up" in str(
        err.value
    )


def test_run_on_the_robot_needs_its_config(capsys, tmp_path):
    from tvfdit.runtime.robot import Episode

    Episode(np.zeros((5, 14), np.float32)).save(tmp_path / "ep.npz")
    with pytest.raises(SystemExit, match=r"needs --config robot\.toml"):
        main(["run", "--robot", "cobotmagic", "--playback", str(tmp_path / "ep.npz")])


# Run in a subprocess: the emulated followers' feedback stops once the loop runs, and the model's
# calls from then on are long torch work (a model that falls behind), still in flight when the run ends.
_FEEDBACK_STOPS = """
import sys, threading
import torch
from tvfdit.cli import main
from tvfdit.robots.cobotmagic.emulator import EmulatedCobotMagic
from tvfdit.runtime import robot as runtime_robot

stopped = threading.Event()
reset, playback = EmulatedCobotMagic.reset, runtime_robot.playback_infer

def reset_then_stop_feedback(self, seed=None):
    reset(self, seed)  # homed: in a moment the firmware's feedback stops
    def stop():
        stopped.wait(0.3)
        for name in ("left_follower", "right_follower"):
            self.emulators[name].feedback_paused.set()
        stopped.set()
    threading.Thread(target=stop, daemon=True).start()

def slow_playback(episode, chunk_size):
    infer = playback(episode, chunk_size)
    a = torch.ones(512, 512)
    def slow(model_input):
        if stopped.is_set():
            for _ in range(4000):  # seconds of matrix products, the GIL released inside each
                a @ a
        return infer(model_input)
    return slow

EmulatedCobotMagic.reset = reset_then_stop_feedback
runtime_robot.playback_infer = slow_playback
sys.exit(main(sys.argv[1:]))
"""


def test_a_run_whose_feedback_stops_ends_with_its_exit_code_not_an_abort(tmp_path):
    """The watchdog holds the arms (FeedbackTimeout), the run ends at --seconds with exit 1, and the
    model's call still in flight is waited for before the process exits (no SIGABRT, 134)."""
    import subprocess
    import sys

    from tvfdit.runtime.robot import Episode

    Episode(np.zeros((200, 14), np.float32)).save(tmp_path / "ep.npz")
    script = tmp_path / "feedback_stops.py"
    script.write_text(_FEEDBACK_STOPS)
    argv = ["run", "--robot", "cobotmagic-emulated", "--config", str(_toml(tmp_path)), "--playback",
            str(tmp_path / "ep.npz"), "--seconds", "1.5"]  # fmt: skip
    p = subprocess.run([sys.executable, str(script), *argv], capture_output=True, text=True, timeout=300)
    assert p.returncode == 1, (p.returncode, p.stderr[-2000:])
    assert "terminate called" not in p.stderr
    assert "FeedbackTimeout: follower arm on 'can_" in p.stdout + p.stderr
    assert "error: the watchdog held the robot" in p.stderr


def _toml(tmp_path):
    """The example robot.toml with a 0.5 s watchdog (homing on a 2-core machine shared with others)."""
    toml = tmp_path / "robot.toml"
    toml.write_text(EXAMPLE.read_text().replace("feedback_timeout_s = 0.1", "feedback_timeout_s = 0.5"))
    return toml
