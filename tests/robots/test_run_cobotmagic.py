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
