"""E-stop triggers: SIGINT calls the e-stop (in a thread) and ends a ``tvfdit run`` on the emulated
CobotMagic with the arms holding."""

import os
import signal
import threading
import time
from dataclasses import replace

import numpy as np

from tvfdit.robots.cobotmagic.estop import EStopTrigger


def test_sigint_calls_the_estop_once_in_a_thread_and_the_handler_is_restored():
    calls, ended = [], []
    before = signal.getsignal(signal.SIGINT)
    with EStopTrigger(
        lambda: calls.append(threading.current_thread().name), on_estop=lambda: ended.append(1)
    ) as t:
        os.kill(os.getpid(), signal.SIGINT)
        assert t.done.wait(2.0)
        os.kill(os.getpid(), signal.SIGINT)  # a second Ctrl-C changes nothing
        time.sleep(0.05)
    assert calls == ["tvfdit-estop"] and ended == [1] and t.reason == "SIGINT"
    assert signal.getsignal(signal.SIGINT) is before


def test_a_key_calls_the_estop_other_keys_do_not():
    calls = []
    read, write = os.pipe()
    try:
        with EStopTrigger(lambda: calls.append(1), key_fd=read) as t:
            os.write(write, b"xq")
            time.sleep(0.3)
            assert calls == []  # not an e-stop key
            os.write(write, b"E")
            assert t.done.wait(2.0)
        assert calls == [1] and t.reason == "key 'e'"
    finally:
        os.close(read)
        os.close(write)


def test_no_trigger_no_estop():
    calls = []
    with EStopTrigger(lambda: calls.append(1)) as t:
        pass
    assert calls == [] and t.reason is None


def _sigint_once_moving(handler_before, built, at_kill):
    """Send SIGINT once the emulated left arm has moved 1.5 degrees under ``tvfdit run`` (never
    while the default handler is there: that would interrupt the test itself)."""
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        if built and built[0]._running and built[0].emulators["left_follower"].q[0] > 1500:
            break
        time.sleep(0.005)
    if signal.getsignal(signal.SIGINT) is not handler_before:
        at_kill.append(built[0].emulators["left_follower"].q[0])
        os.kill(os.getpid(), signal.SIGINT)


def test_sigint_stops_a_run_on_the_emulated_cobotmagic_and_the_arms_hold(tmp_path, capsys, monkeypatch):
    from tvfdit.cli import main
    from tvfdit.robots.cobotmagic import emulator
    from tvfdit.robots.cobotmagic.config import EXAMPLE, load_config
    from tvfdit.runtime.robot import Episode

    home = np.asarray(load_config(EXAMPLE).home, np.float32)
    n = 500  # 10 s at 50 Hz: the e-stop comes long before the end
    actions = home + np.linspace(0, 1, n, dtype=np.float32)[:, None] * np.r_[1.0, [0.0] * 13].astype(
        np.float32
    )
    Episode(actions).save(tmp_path / "ep.npz")
    built = []
    factory = emulator.emulated_cobotmagic
    monkeypatch.setattr(
        emulator,
        "emulated_cobotmagic",
        lambda c, *a, **k: (
            built.append(
                factory(replace(c, feedback_timeout_s=0.5), *a, start=tuple(home), rate_hz=100.0, **k)
            )
            or built[-1]
        ),
    )
    at_kill = []
    handler = signal.getsignal(signal.SIGINT)
    threading.Thread(target=_sigint_once_moving, args=(handler, built, at_kill), daemon=True).start()
    t0 = time.monotonic()
    code = main(
        ["run", "--robot", "cobotmagic-emulated", "--playback", str(tmp_path / "ep.npz"), "--seconds", "10"]
    )
    assert code == 130 and time.monotonic() - t0 < 8
    assert "emergency stop: the arms hold their position" in capsys.readouterr().out
    emu = built[0].emulators["left_follower"]
    assert all(emu.enabled) and not emu.estopped  # "hold": motors on, no firmware stop
    frames = [c.values[0] for c in emu.commands if c.can_id == 0x155]
    # the hold is where the arm was at the e-stop, give or take 0.1 s of the 0.1 rad/s ramp
    assert at_kill and abs(frames[-1] - at_kill[0]) < 600
    assert abs(emu.q[0] - frames[-1]) < 100  # and the arm is there
