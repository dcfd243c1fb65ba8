import numpy as np
import pytest

from tvfdit.runtime.robot import aloha_description
from tvfdit.runtime.safety import SafetyConfig, SafetyLayer, clamp_to_limits, limit_rate

from .helpers import assert_safe_command, outside

PERIOD = 0.02  # ALOHA's 50 Hz
SETTLE = SafetyConfig().settle_readings


def _aloha():
    d = aloha_description()
    return d, np.asarray(d.home, np.float32), np.asarray(d.max_delta, np.float32)


def started(d, q, config=None, t0=0.0):
    """A layer that has seen ``SETTLE`` agreeing readings of ``q`` (ticks 0 .. SETTLE-1, 50 Hz) and
    sent its first command, a hold at ``q``; returns (layer, next tick)."""
    layer = SafetyLayer(d, config)
    for k in range(SETTLE):
        out = layer.step(k, None, q, now=t0 + k * PERIOD)
        assert (out.command is None) == (k < SETTLE - 1)
    assert np.array_equal(out.command, q) and out.kind == "hold"
    return layer, SETTLE


def test_clamp_and_rate_limit_functions():
    out, n = clamp_to_limits(np.array([-2.0, 0.5, 3.0]), np.array([-1.0, -1, -1]), np.array([1.0, 1, 1]))
    assert out.tolist() == [-1, 0.5, 1] and n == 2
    out, n = limit_rate(np.array([1.0, 0.05, -1.0]), np.zeros(3), np.full(3, 0.1))
    np.testing.assert_allclose(out, [0.1, 0.05, -0.1])
    assert n == 2


def test_layer_takes_aloha_limits_from_the_description():
    d, home, _ = _aloha()
    layer, k0 = started(d, home)
    wild = home.copy()
    wild[1] = -5.0  # left shoulder far below its -1.85 rad limit
    wild[6] = 2.0  # left gripper above 1 (fully open)
    first = layer.step(k0, wild, home, now=k0 * PERIOD)
    # the change per tick is limited to pi / 50 rad for joints and 5 / 50 for the gripper
    assert first.command[1] == pytest.approx(home[1] - np.pi / 50)
    assert first.command[6] == pytest.approx(home[6] + 0.1)
    assert first.rate_limited == 2
    cmd = first.command
    for k in range(k0 + 1, k0 + 200):
        cmd = layer.step(k, wild, cmd, now=k * PERIOD).command  # the arm follows
    assert cmd[1] == pytest.approx(-1.85005) and cmd[6] == pytest.approx(1.0)  # clamped at the limits
    assert layer.stats.clamped_ticks == 200 and layer.stats.rate_limited_ticks > 10


def test_hold_repeats_last_command_and_rejects_nonfinite():
    d, home, _ = _aloha()
    layer = SafetyLayer(d)
    assert layer.step(0, None, None, now=0.0).command is None  # nothing to hold yet: send nothing
    layer, k = started(d, home)
    held = layer.step(k, None, home, now=k * PERIOD)
    assert held.held == "hold" and np.array_equal(held.command, home)
    bad = home.copy()
    bad[3] = np.nan
    rejected = layer.step(k + 1, bad, home, now=(k + 1) * PERIOD)
    assert rejected.held == "action rejected: non-finite values at joints ['left_forearm_roll']"
    assert rejected.kind == "rejected" and np.array_equal(rejected.command, home)
    assert layer.stats.rejected_actions == 1 and layer.stats.events[-1].kind == "rejected_action"


def test_watchdog_trips_holds_reports_and_clears():
    d, home, _ = _aloha()
    config = SafetyConfig(observation_timeout_s=0.1, action_timeout_s=0.3, startup_timeout_s=1.0)
    layer, k = started(d, home, config)
    target = home + 0.01

    def step(i, action, **kw):
        return layer.step(k + i, action, home, now=(k + i) * PERIOD, **kw)

    assert step(0, target).held is None
    sent = step(1, target + 0.01, observation_age_s=0.15).command  # camera stopped
    assert np.array_equal(sent, target) and "no fresh observation" in layer.tripped
    assert step(2, target + 0.02, observation_age_s=0.2).held.startswith("no fresh observation")
    assert step(3, target, action_age_s=0.35).held.startswith("no new action chunk")
    assert step(4, target + 0.02).held is None  # both back: it clears
    kinds = [e.kind for e in layer.stats.events]
    assert kinds == ["watchdog_trip", "watchdog_clear"]  # one trip: the reason changed while tripped
    assert layer.stats.watchdog_trips == 1 and layer.stats.watchdog_ticks == 3
    assert step(5, None, action_age_s=0.9, has_chunk=False).held == "hold"  # startup: still waiting
    assert "after start" in step(6, None, action_age_s=1.5, has_chunk=False).held


def test_config_validation():
    with pytest.raises(ValueError, match="action_timeout_s=0"):
        SafetyConfig(action_timeout_s=0)
    for bad in (dict(settle_readings=1), dict(settle_readings=True), dict(tracking_tolerance=np.nan),
                dict(tracking_timeout_s=-1), dict(measurement_margin=0.9)):  # fmt: skip
        with pytest.raises(ValueError, match=next(iter(bad))):
            SafetyConfig(**bad)


def test_rate_limit_leaves_allowed_moves_exactly_as_asked():
    prev = np.array([0.1, 0.2, 0.3], dtype=np.float32)
    action = prev + np.array([0.01, -0.02, 0.5], dtype=np.float32)  # only the last exceeds 0.05
    out, n = limit_rate(action, prev, np.full(3, 0.05, dtype=np.float32))
    assert n == 1
    assert out[0] == action[0] and out[1] == action[1]  # bit-exact: no float round-off counted as a change
    assert out[2] == pytest.approx(0.35)



# ---- the start: a command starts only from a proven measurement ------------------------------


def test_a_nan_measurement_is_never_sent_and_the_first_command_starts_from_a_proven_one():
    d, home, md = _aloha()
    layer = SafetyLayer(d)
    reading = home.copy()
    reading[2] = np.nan  # one joint's encoder reads NaN
    for k in range(6):  # before the first chunk: "hold" used to repeat this reading, NaN included
        out = layer.step(k, None, reading, has_chunk=False, now=k * PERIOD)
        assert out.command is None and out.kind == "none"
    assert layer.stats.events[0].kind == "bad_measurement" and "left_elbow" in layer.stats.events[0].reason
    far = home.copy()
    far[2] += 3.146  # the first chunk is far from where the arm is
    outs = [layer.step(k, far, home, now=k * PERIOD) for k in range(6, 6 + SETTLE)]  # the reading is back
    assert [o.command is None for o in outs] == [True] * (SETTLE - 1) + [False]
    assert layer.stats.unknown_position_ticks == 6 + SETTLE - 1
    first = outs[-1]
    assert_safe_command(d, first.command, home)
    assert first.command[2] == pytest.approx(home[2] + md[2]) and first.rate_limited == 1


def test_one_glitched_first_reading_does_not_move_the_arm():
    """The audit's case: the first reading has joint 0 at 4.0 rad (the arm is at 0.0 and every later
    reading says so). The first command used to be 3.94 rad, and ramped back from there."""
    d, home, md = _aloha()
    true_q = home.copy()
    true_q[0] = 0.0
    for glitch in (4.0, 2.0, -1.0):  # outside the limits, and two inside them that disagree
        layer = SafetyLayer(d)
        first = true_q.copy()
        first[0] = glitch
        commands = []
        for k in range(40):
            out = layer.step(k, None, first if k == 0 else true_q, has_chunk=False, now=k * PERIOD)
            if out.command is not None:
                commands.append(out.command)
        assert commands, "never started"
        assert all(np.max(np.abs(c - true_q)) <= md.max() for c in commands), f"glitch {glitch}"
        assert layer.stats.sensor_faults == 1 and layer.stats.events[0].kind == "bad_measurement"
        assert "['left_waist']" in layer.stats.events[0].reason
        assert len(commands) == 40 - SETTLE  # the glitch cost one tick: the window restarts after it


def test_a_glitch_among_the_settling_readings_is_outvoted_by_the_median():
    d, home, md = _aloha()
    layer = SafetyLayer(d)
    near = home.copy()
    near[3] += 0.9 * float(md[3])  # agrees with both neighbours (within one tick's motion), yet wrong
    readings = [home, near, home]
    outs = [layer.step(k, None, q, now=k * PERIOD) for k, q in enumerate(readings)]
    assert np.array_equal(outs[-1].reference, home) and np.array_equal(outs[-1].command, home)


def test_a_reading_outside_the_limits_is_a_sensor_fault_and_within_the_margin_comes_back():
    d, home, _md = _aloha()
    start = home.copy()
    start[1] = -1.85005 - 0.05  # the left shoulder 0.05 rad below its limit: within 2% of its range
    layer = SafetyLayer(d)
    outs = [layer.step(k, None, start, now=k * PERIOD) for k in range(SETTLE)]
    first = outs[-1]
    assert np.array_equal(first.reference, start) and first.command[1] == np.float32(-1.85005)
    assert_safe_command(d, first.command, start)  # back at the limit in one step (0.05 < 0.063 rad)
    for bogus in (-1.85005 - 0.86, 40.0):  # used to be trusted up to half the range outside
        q = home.copy()
        q[1] = bogus
        fresh = SafetyLayer(d)
        assert all(fresh.step(i, home, q, now=i * PERIOD).command is None for i in range(10))
        reason = fresh.stats.events[-1].reason
        assert "['left_shoulder'] read outside their limits" in reason and "sensor fault" in reason


def test_a_nan_joint_does_not_disable_the_rate_limit_for_that_joint():
    d, home, _ = _aloha()
    layer, k0 = started(d, home)
    prev = layer.previous
    for k, action in enumerate([np.full(14, np.nan, np.float32), home + 3.0, home - 3.0, home], start=k0):
        out = layer.step(k, action, np.full(14, np.nan, np.float32), now=k * PERIOD)
        assert_safe_command(d, out.command, prev)
        prev = out.command


def test_bad_actions_and_ages_hold_instead_of_raising():
    d, home, _ = _aloha()
    layer, k0 = started(d, home)
    for k, action in enumerate([home[:7], "left", object(), np.full((2, 14), 0.1)], start=k0):
        out = layer.step(k, action, home, now=k * PERIOD)
        assert out.kind == "rejected" and np.array_equal(out.command, home)
    assert layer.stats.rejected_actions == 4
    for age in (np.nan, np.inf, -np.inf):
        assert layer.step(9, home, home, observation_age_s=age, now=9 * PERIOD).kind == "watchdog"
        assert layer.step(9, home, home, action_age_s=age, now=9 * PERIOD).kind == "watchdog"


# ---- the speed limit is per second, whatever the call rate ------------------------------------


def test_the_rate_limit_counts_time_not_calls():
    d, home, md = _aloha()
    far = home + 3.0
    layer, k = started(d, home)
    t0 = (k - 1) * PERIOD  # when the first command was sent
    # a tight loop: 100 calls in 0.08 s (the audit's CobotMagic case: 10 calls moved 0.6 rad)
    for i in range(1, 101):
        out = layer.step(k, far, layer.previous, now=t0 + i * 0.0008)
        k += 1
    moved = np.abs(out.command - home)[:6]
    velocity = np.asarray(d.max_velocity[:6])
    assert np.all(moved <= velocity * 0.08 + 1e-5) and np.all(moved >= velocity * 0.08 - 1e-4)
    # at 50 Hz, a full tick's step each time
    before = out.command
    out = layer.step(k, far, before, now=t0 + 0.08 + PERIOD)
    np.testing.assert_allclose(np.abs(out.command - before)[:6], md[:6], rtol=1e-5)
    # a stall of a second earns no bigger step than one tick's
    before = out.command
    out = layer.step(k + 1, far, before, now=t0 + 1.1)
    assert_safe_command(d, out.command, before)
    # a clock that goes back, or is not a number, earns no motion
    for now in (t0, np.nan, np.inf, "soon"):
        again = layer.step(k + 2, far, out.command, now=now)
        assert np.array_equal(again.command, out.command) and np.all(again.max_step == 0)


def test_without_now_the_layer_reads_its_clock():
    d, home, md = _aloha()
    t = [100.0]
    layer = SafetyLayer(d, clock=lambda: t[0])
    for _ in range(SETTLE):
        layer.step(0, None, home)
        t[0] += PERIOD
    t[0] = 100.0 + (SETTLE - 1) * PERIOD + 0.005  # a quarter of a tick after the first command
    out = layer.step(1, home + 1.0, home)
    np.testing.assert_allclose(np.abs(out.command - home)[:6], md[:6] * 0.25, rtol=1e-4)


# ---- later readings: the arm must follow ----------------------------------------------------


def test_an_arm_that_does_not_follow_latches_a_fault_that_holds_until_reset():
    d, home, _ = _aloha()
    layer, k = started(d, home)
    target = home.copy()
    target[8] += 1.0  # the right shoulder moves a rad; its reading stays put (a collision, a dead motor)
    target[6] = 0.0  # the left gripper closes on an object and stays open at 0.1: exempt
    held_at = None
    for i in range(60):
        out = layer.step(k + i, target, home, now=(k + i) * PERIOD)
        if out.kind == "fault":
            held_at = out.command if held_at is None else held_at
            assert np.array_equal(out.command, held_at)  # no new motion while the fault holds
    fault = layer.stats.fault
    assert fault is not None and "['right_shoulder'] do not follow" in fault and "gripper" not in fault
    assert layer.fault == fault and layer.stats.fault_ticks > 20
    assert [e.kind for e in layer.stats.events].count("fault") == 1
    assert np.abs(held_at[8] - home[8]) <= 0.5 + float(d.max_delta[8])  # caught within the tolerance
    layer.reset()
    assert layer.fault is None and layer.step(0, target, home, now=10.0).command is None  # proven anew


def test_single_glitches_mid_run_are_sensor_faults_that_move_nothing():
    d, home, _md = _aloha()
    layer, k = started(d, home)
    rng = np.random.default_rng(3)
    for i in range(300):
        q = layer.previous.copy()  # the arm follows perfectly
        if i % 7 == 3:
            q[rng.integers(14)] = rng.choice([4.0, -2.5, np.nan, 1.0])
        out = layer.step(k + i, home, q, now=(k + i) * PERIOD)
        assert out.kind in ("action",) and np.array_equal(out.command, home)
    assert layer.fault is None and layer.stats.sensor_faults >= 40


def test_readings_that_stay_unusable_latch_a_fault():
    d, home, _ = _aloha()
    layer, k = started(d, home)
    bad = home.copy()
    bad[5] = 9.0
    kinds = [layer.step(k + i, home, bad, now=(k + i) * PERIOD).kind for i in range(40)]
    assert kinds[0] == "action" and kinds[-1] == "fault"
    assert "unusable" in layer.fault and layer.stats.sensor_faults >= 25


def test_resume_from_takes_a_driver_sent_command_as_the_reference():
    d, home, md = _aloha()
    layer = SafetyLayer(d)
    assert not layer.resume_from(np.full(14, np.nan)) and not layer.resume_from(home + 9.0)
    assert layer.previous is None
    assert layer.resume_from(home, now=1.0)
    out = layer.step(0, home + 1.0, None, now=1.0 + PERIOD)
    np.testing.assert_allclose(out.command - home, md, rtol=1e-5)


# ---- random faults -------------------------------------------------------------------------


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
    """Five thousand ticks of random actions, measurements, ages, clocks and resets: every command
    sent is finite, inside the limits (or ramping back) and within the time-based rate limit of the
    one before."""
    d, home, _ = _aloha()
    rng = np.random.default_rng(19)
    layer = SafetyLayer(d, SafetyConfig(observation_timeout_s=0.1, action_timeout_s=0.3, startup_timeout_s=1))
    previous = None
    true_q = home.copy()
    now = 0.0
    for k in range(5000):
        if rng.random() < 0.01:
            layer.reset()
            previous = None
            true_q = (home + rng.normal(0, 0.5, 14)).astype(np.float32)  # maybe outside the limits
        qpos = _random_vector(rng, d, true_q) if rng.random() < 0.3 else true_q.copy()
        ages = rng.choice(
            [0.0, 0.05, 0.25, 2.0, np.nan, np.inf, -1.0], 2, p=[0.7, 0.1, 0.05, 0.05, 0.04, 0.03, 0.03]
        )
        now += rng.choice([PERIOD, 0.001, 0.0, 0.5, -0.01], p=[0.8, 0.08, 0.04, 0.04, 0.04])
        out = layer.step(
            k, _random_vector(rng, d, true_q), qpos,
            observation_age_s=ages[0], action_age_s=ages[1], has_chunk=bool(rng.random() < 0.9), now=now,
        )  # fmt: skip
        if out.command is None:
            assert previous is None  # once a command was sent, there is always one to hold
            continue
        if previous is None:  # the first command starts from a proven measurement, inside the margin
            assert out.reference is not None
            span = np.asarray(d.joint_high) - np.asarray(d.joint_low)
            low, high = np.asarray(d.joint_low), np.asarray(d.joint_high)
            assert np.all(outside(out.reference, low, high) <= 0.02 * span + 1e-6)
            reference = out.reference
        else:
            reference = previous
            assert np.array_equal(out.reference, previous)
        assert_safe_command(d, out.command, reference, out.max_step)
        previous = true_q = out.command
    s = layer.stats
    assert s.rejected_actions > 200 and s.watchdog_ticks > 500 and s.unknown_position_ticks > 0
    assert s.clamped_ticks > 100 and s.rate_limited_ticks > 500 and len(s.events) <= s.max_events
    assert s.sensor_faults > 100


def test_glitched_readings_never_put_a_command_more_than_a_step_from_the_arm():
    """The audit's random-fault run: 40 episodes of 200 ticks, 5% NaN readings, 5% readings of 4.0 and
    5% single-tick in-limit glitches, the true arm always inside its limits and following each command.
    No command may ever be more than one rate step from where the arm really is (it used to send 28
    commands outside the limits, each from trusting a glitch at the start)."""
    d, home, md = _aloha()
    rng = np.random.default_rng(2026)
    low, high = np.asarray(d.joint_low, np.float32), np.asarray(d.joint_high, np.float32)
    sent = 0
    for episode in range(40):
        layer = SafetyLayer(d)
        true_q = np.clip(home + rng.normal(0, 0.3, 14), low, high).astype(np.float32)
        target = np.clip(home + rng.normal(0, 0.5, 14), low, high).astype(np.float32)
        for k in range(200):
            q = true_q.copy()
            r = rng.random()
            if r < 0.05:
                q[rng.integers(14)] = np.nan
            elif r < 0.10:
                q[rng.integers(14)] = 4.0
            elif r < 0.15:
                j = rng.integers(14)
                q[j] = rng.uniform(low[j], high[j])
            out = layer.step(k, target if k > 20 else None, q, now=episode * 100 + k * PERIOD)
            if out.command is None:
                continue
            sent += 1
            assert np.all(np.abs(out.command.astype(np.float64) - true_q) <= md + 1e-6), (episode, k)
            assert np.all(outside(out.command, low, high) == 0)
            true_q = out.command.copy()  # a stiff servo
        assert layer.fault is None
    assert sent > 40 * 150
