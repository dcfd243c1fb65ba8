import numpy as np
import pytest

from tvfdit.runtime.robot import aloha_description
from tvfdit.runtime.safety import SafetyConfig, SafetyLayer, clamp_to_limits, limit_rate


def test_clamp_and_rate_limit_functions():
    out, n = clamp_to_limits(np.array([-2.0, 0.5, 3.0]), np.array([-1.0, -1, -1]), np.array([1.0, 1, 1]))
    assert out.tolist() == [-1, 0.5, 1] and n == 2
    out, n = limit_rate(np.array([1.0, 0.05, -1.0]), np.zeros(3), np.full(3, 0.1))
    np.testing.assert_allclose(out, [0.1, 0.05, -0.1])
    assert n == 2


def test_layer_takes_aloha_limits_from_the_description():
    d = aloha_description()
    layer = SafetyLayer(d)
    home = np.asarray(d.home, np.float32)
    wild = home.copy()
    wild[1] = -5.0  # left shoulder far below its -1.85 rad limit
    wild[6] = 2.0  # left gripper above 1 (fully open)
    first = layer.step(0, wild, home)
    # the change per tick is limited to pi / 50 rad for joints and 5 / 50 for the gripper
    assert first.command[1] == pytest.approx(home[1] - np.pi / 50)
    assert first.command[6] == pytest.approx(home[6] + 0.1)
    assert first.rate_limited == 2
    cmd = first.command
    for k in range(1, 200):
        cmd = layer.step(k, wild, cmd).command
    assert cmd[1] == pytest.approx(-1.85005) and cmd[6] == pytest.approx(1.0)  # clamped at the limits
    assert layer.stats.clamped_ticks == 200 and layer.stats.rate_limited_ticks > 10


def test_hold_repeats_last_command_and_rejects_nonfinite():
    d = aloha_description()
    layer = SafetyLayer(d)
    home = np.asarray(d.home, np.float32)
    assert layer.step(0, None, None).command is None  # nothing to hold yet: send nothing
    held = layer.step(1, None, home)
    assert held.held == "hold" and np.array_equal(held.command, home)
    bad = home.copy()
    bad[3] = np.nan
    rejected = layer.step(2, bad, home)
    assert rejected.held == "non-finite action rejected" and np.array_equal(rejected.command, home)
    assert layer.stats.nonfinite_actions == 1 and layer.stats.events[-1].kind == "nonfinite_action"


def test_watchdog_trips_holds_reports_and_clears():
    d = aloha_description()
    layer = SafetyLayer(
        d, SafetyConfig(observation_timeout_s=0.1, action_timeout_s=0.3, startup_timeout_s=1.0)
    )
    home = np.asarray(d.home, np.float32)
    target = home + 0.01
    assert layer.step(0, target, home).held is None
    sent = layer.step(1, target + 0.01, home, observation_age_s=0.15).command  # camera stopped
    assert np.array_equal(sent, target) and "no fresh observation" in layer.tripped
    assert layer.step(2, target + 0.02, home, observation_age_s=0.2).held.startswith("no fresh observation")
    assert layer.step(3, target, home, action_age_s=0.35).held.startswith("no new action chunk")
    assert layer.step(4, target + 0.02, home).held is None  # both back: it clears
    kinds = [e.kind for e in layer.stats.events]
    assert kinds == ["watchdog_trip", "watchdog_clear"]  # one trip: the reason changed while tripped
    assert layer.stats.watchdog_trips == 1 and layer.stats.watchdog_ticks == 3
    assert (
        layer.step(5, None, home, action_age_s=0.9, has_chunk=False).held == "hold"
    )  # startup: still waiting
    assert "after start" in layer.step(6, None, home, action_age_s=1.5, has_chunk=False).held


def test_config_validation():
    with pytest.raises(ValueError, match="action_timeout_s=0"):
        SafetyConfig(action_timeout_s=0)


def test_rate_limit_leaves_allowed_moves_exactly_as_asked():
    prev = np.array([0.1, 0.2, 0.3], dtype=np.float32)
    action = prev + np.array([0.01, -0.02, 0.5], dtype=np.float32)  # only the last exceeds 0.05
    out, n = limit_rate(action, prev, np.full(3, 0.05, dtype=np.float32))
    assert n == 1
    assert out[0] == action[0] and out[1] == action[1]  # bit-exact: no float round-off counted as a change
    assert out[2] == pytest.approx(0.35)
