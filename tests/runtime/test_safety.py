import numpy as np
import pytest

from tvfdit.runtime.robot import aloha_description
from tvfdit.runtime.safety import SafetyConfig, SafetyLayer, clamp_to_limits, limit_rate

from .helpers import assert_safe_command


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
    assert rejected.held == "action rejected: non-finite values at joints ['left_forearm_roll']"
    assert rejected.kind == "rejected" and np.array_equal(rejected.command, home)
    assert layer.stats.rejected_actions == 1 and layer.stats.events[-1].kind == "rejected_action"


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


# ---- issue: the layer trusted the measured joints --------------------------------------------


def _aloha():
    d = aloha_description()
    return d, np.asarray(d.home, np.float32), np.asarray(d.max_delta, np.float32)


def test_a_nan_measurement_is_never_sent_and_the_first_command_starts_from_a_real_one():
    d, home, md = _aloha()
    layer = SafetyLayer(d)
    reading = home.copy()
    reading[2] = np.nan  # one joint's encoder reads NaN
    for k in range(6):  # before the first chunk: "hold" used to repeat this reading, NaN included
        out = layer.step(k, None, reading, has_chunk=False)
        assert out.command is None and out.kind == "none"
    assert layer.stats.unknown_position_ticks == 6 and layer.stats.events[0].kind == "bad_measurement"
    far = home.copy()
    far[2] += 3.146  # the first chunk is far from where the arm is
    first = layer.step(6, far, home)  # the reading is back
    assert_safe_command(d, first.command, home)
    assert first.command[2] == pytest.approx(home[2] + md[2]) and first.rate_limited == 1


def test_a_nan_joint_does_not_disable_the_rate_limit_for_that_joint():
    d, home, _ = _aloha()
    layer = SafetyLayer(d)
    prev = layer.step(0, home, home).command
    for k, action in enumerate([np.full(14, np.nan, np.float32), home + 3.0, home - 3.0, home], start=1):
        out = layer.step(k, action, np.full(14, np.nan, np.float32))
        assert_safe_command(d, out.command, prev)
        prev = out.command


def test_a_robot_outside_its_limits_ramps_back_at_the_rate_limit():
    d, home, md = _aloha()
    layer = SafetyLayer(d)
    start = home.copy()
    start[1] = -1.85005 - 0.86  # the left shoulder 0.86 rad below its limit (within the margin)
    out = layer.step(0, home, start)  # used to jump 0.86 rad back in one tick
    assert_safe_command(d, out.command, start)
    assert out.command[1] == pytest.approx(start[1] + md[1])
    prev, ticks = out.command, 1
    while prev[1] < -1.85005:
        out = layer.step(ticks, None, start)  # holding ramps back too
        assert_safe_command(d, out.command, prev)
        prev, ticks = out.command, ticks + 1
    assert ticks == int(np.ceil(0.86 / md[1]))  # at the rate limit, not slower
    bogus = home.copy()
    bogus[4] = 40.0  # a reading far outside anything the arm can reach: a sensor fault
    fresh = SafetyLayer(d)
    assert fresh.step(0, home, bogus).command is None
    assert "further outside their limits" in fresh.stats.events[-1].reason


def test_bad_actions_and_ages_hold_instead_of_raising():
    d, home, _ = _aloha()
    layer = SafetyLayer(d)
    layer.step(0, home, home)
    for k, action in enumerate([home[:7], "left", object(), np.full((2, 14), 0.1)], start=1):
        out = layer.step(k, action, home)
        assert out.kind == "rejected" and np.array_equal(out.command, home)
    assert layer.stats.rejected_actions == 4
    for age in (np.nan, np.inf, -np.inf):
        assert layer.step(9, home, home, observation_age_s=age).kind == "watchdog"
        assert layer.step(9, home, home, action_age_s=age).kind == "watchdog"


def _random_vector(rng: np.random.Generator, d, centre: np.ndarray) -> object:
    """Anything a broken model or sensor could produce, mostly plausible."""
    r = rng.random()
    if r < 0.08:
        return None
    span = np.asarray(d.joint_high) - np.asarray(d.joint_low)
    x = (centre + rng.normal(0, 1, 14) * span * rng.choice([0.01, 0.2, 1.0])).astype(np.float32)
    if r < 0.16:
        x[rng.integers(14, size=rng.integers(1, 4))] = rng.choice([np.nan, np.inf, -np.inf])
    elif r < 0.20:
        x[rng.integers(14)] = rng.choice([1e30, -3e38, 1e6])
    elif r < 0.23:
        return x[: rng.integers(0, 14)]
    elif r < 0.25:
        return ("x", 3.0, [1, 2])[rng.integers(3)]
    return x


def test_random_faults_never_break_the_invariants():
    """Five thousand ticks of random actions, measurements, ages and resets: every command sent is
    finite, inside the limits (or ramping back) and within the rate limit of the one before."""
    d, home, _ = _aloha()
    rng = np.random.default_rng(19)
    layer = SafetyLayer(d, SafetyConfig(observation_timeout_s=0.1, action_timeout_s=0.3, startup_timeout_s=1))
    previous = None
    true_q = home.copy()
    for k in range(5000):
        if rng.random() < 0.01:
            layer.reset()
            previous = None
            true_q = (home + rng.normal(0, 0.5, 14)).astype(np.float32)  # maybe outside the limits
        qpos = _random_vector(rng, d, true_q) if rng.random() < 0.3 else true_q.copy()
        ages = rng.choice(
            [0.0, 0.05, 0.25, 2.0, np.nan, np.inf, -1.0], 2, p=[0.7, 0.1, 0.05, 0.05, 0.04, 0.03, 0.03]
        )
        out = layer.step(
            k, _random_vector(rng, d, true_q), qpos,
            observation_age_s=ages[0], action_age_s=ages[1], has_chunk=bool(rng.random() < 0.9),
        )  # fmt: skip
        if out.command is None:
            assert previous is None  # once a command was sent, there is always one to hold
            continue
        if previous is None:  # the first command starts from the measurement of this very tick
            assert out.reference is not None and np.array_equal(out.reference, qpos)
            reference = np.asarray(qpos, np.float32)
        else:
            reference = previous
            assert np.array_equal(out.reference, previous)
        assert_safe_command(d, out.command, reference)
        previous = true_q = out.command
    s = layer.stats
    assert s.rejected_actions > 200 and s.watchdog_ticks > 500 and s.unknown_position_ticks > 0
    assert s.clamped_ticks > 100 and s.rate_limited_ticks > 500 and len(s.events) <= s.max_events
