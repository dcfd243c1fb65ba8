"""The recorder's keys, their state machine, and the status display's text."""

from __future__ import annotations

import io

import pytest

from tvfdit.robots.record_ui import CameraLine, Display, Phase, Session, format_status, percentiles_ms


def _keys(session: Session, keys: str) -> list[str]:
    out = []
    for k in keys:
        out += session.key(k)
    return out


def test_space_starts_and_stops_then_k_keeps_and_d_discards():
    s = Session(wanted=3)
    assert s.poll() == [] and s.phase is Phase.IDLE  # not auto: waits for a key
    assert s.key("k") == [] and s.key("d") == []  # nothing to keep or discard yet
    assert s.key(" ") == ["start"] and s.phase is Phase.RECORDING
    assert s.key(" ") == ["stop"] and s.phase is Phase.REVIEW
    assert s.key(" ") == [] and s.phase is Phase.REVIEW  # a stopped episode needs k or d
    assert s.key("K") == ["keep"] and s.phase is Phase.IDLE and s.kept == 1
    assert _keys(s, " d") == ["start", "stop", "discard"] and s.discarded == 1  # d while recording
    assert _keys(s, " k") == ["start", "stop", "keep"] and s.kept == 2
    assert _keys(s, "  d") == ["start", "stop", "discard"] and s.discarded == 2
    assert _keys(s, " k") == ["start", "stop", "keep", "done"] and s.phase is Phase.DONE
    assert _keys(s, " kdq") == []  # done: keys mean nothing


@pytest.mark.parametrize(
    ("before", "actions"),
    [("", ["quit"]), (" ", ["discard", "quit"]), ("  ", ["discard", "quit"]), (" k", ["quit"])],
)
def test_q_quits_and_discards_the_episode_not_kept(before, actions):
    s = Session(wanted=5)
    _keys(s, before)
    assert s.key("q") == actions and s.phase is Phase.DONE


@pytest.mark.parametrize("key", ["e", "E", "\x1b"])
def test_e_or_esc_is_the_emergency_stop_then_quit(key):
    s = Session(wanted=2)
    assert s.key(key) == ["estop", "quit"] and s.phase is Phase.DONE
    s = Session(wanted=2)
    _keys(s, " ")
    assert s.key(key) == ["discard", "estop", "quit"]


def test_the_length_cap_stops_for_review_or_keeps_in_auto_mode():
    s = Session(wanted=2)
    assert s.at_cap() == []  # idle: nothing to stop
    s.key(" ")
    assert s.at_cap() == ["stop"] and s.phase is Phase.REVIEW
    auto = Session(wanted=2, auto=True)
    assert auto.poll() == ["start"] and auto.poll() == []
    assert auto.at_cap() == ["stop", "keep"] and auto.phase is Phase.IDLE
    assert auto.poll() == ["start"]
    assert auto.at_cap() == ["stop", "keep", "done"] and auto.phase is Phase.DONE
    assert auto.poll() == []
    with pytest.raises(ValueError, match="wanted=0"):
        Session(wanted=0)


def test_status_lines():
    errors = [0.001, -0.002, 0.0005, 0.004]  # |x| ms: 1, 2, 0.5, 4
    p50, p99 = percentiles_ms(errors)
    assert p50 == pytest.approx(1.5) and p99 == pytest.approx(2 + 0.97 * 2)  # numpy linear interpolation
    cams = [CameraLine("top", 30.04, 0, "ok"), CameraLine("left_wrist", 0.0, 3, "stale")]
    lines = format_status(Phase.RECORDING, 4, 3, 10, 12.345, 49.96, errors, 2, cams)
    assert lines == [
        "[RECORDING] episode 4  kept 3/10    12.3 s  tick  50.0 Hz  period error p50 1.50 p99 3.94 ms  missed 2",
        "  cameras: top 30.0 fps drop 0  left_wrist  0.0 fps drop 3 STALE",
        "  keys: space start/stop · k keep · d discard · q quit · e/Esc e-stop",
    ]
    quiet = format_status(Phase.IDLE, 0, 0, 1, 0.0, 50.0, [], 0, keys=False)
    assert quiet == [
        "[     IDLE] episode 0  kept 0/1     0.0 s  tick  50.0 Hz  period error p50 nan p99 nan ms  missed 0"
    ]


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_display_redraws_in_place_on_a_terminal_and_appends_elsewhere():
    tty = _Tty()
    d = Display(tty, period_s=0.5)
    assert d.due(0.0)
    d.show(["a", "b"], now=0.0)
    assert not d.due(0.4) and d.due(0.5)
    d.show(["c", "d"], now=0.5)
    d.message("kept")
    assert tty.getvalue() == "\x1b[2Ka\n\x1b[2Kb\n" + "\x1b[2F\x1b[2Kc\n\x1b[2Kd\n" + "\x1b[2F\x1b[Jkept\n"
    pipe = io.StringIO()
    p = Display(pipe)
    p.show(["a"], 0.0)
    p.show(["b"], 1.0)
    p.message("kept")
    assert pipe.getvalue() == "a\nb\nkept\n"
