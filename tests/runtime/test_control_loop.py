"""The loop's structural guarantees with a fake model: no waiting, sourced actions, stale skipping,
holds and watchdog reported, errors surfaced. Wall-clock bounds are kept loose on purpose (a loaded
CI machine); the speed targets live in ``tvfdit bench runtime``."""

import threading
import time

import numpy as np
import pytest

from tvfdit.runtime.async_runner import AsyncPolicyRunner, PolicyError, RunnerConfig
from tvfdit.runtime.control_loop import ControlConfig, ControlLoop, TickRecord
from tvfdit.runtime.ensemble import EnsembleConfig
from tvfdit.runtime.fakes import FakeModel
from tvfdit.runtime.safety import SafetyConfig, SafetyLayer

from .helpers import CountingRobot, small_spec

PERIOD = 0.02
UNSENT = SafetyConfig().settle_readings - 1  # ticks before the start is proven: nothing sent


def make_loop(model, robot=None, mode="temporal", safety=None, control=None):
    robot = robot or CountingRobot()
    records: list[TickRecord] = []
    runner = AsyncPolicyRunner(model, model.spec, RunnerConfig(ensemble=EnsembleConfig(mode=mode)))
    layer = SafetyLayer(robot.description, safety or SafetyConfig(action_timeout_s=10.0))
    loop = ControlLoop(robot, runner, layer, control or ControlConfig(), on_tick=records.append)
    return loop, records, robot


def check_sourcing(records: list[TickRecord], model: FakeModel) -> None:
    """Every tick is a chunk row meant for that very tick, or a hold of the last chunk action."""
    produced = {tick: end for tick, _, end in model.calls}
    last = None
    for r in records:
        if r.source == "unknown":  # the start is not proven yet: nothing was sent
            assert r.tick < UNSENT and r.command is None
            continue
        if r.source == "chunk":
            assert r.stamps and r.proposed[0] == r.tick  # column 0 = the tick a row is for
            for s in r.stamps:
                assert s <= r.tick < s + model.spec.chunk_size
                assert produced[s] <= r.end  # the chunk existed before the tick finished
            last = r.proposed
        else:
            assert r.source == "hold" and r.stamps == ()
            assert (last is None and r.proposed is None) or np.array_equal(r.proposed, last)


@pytest.mark.parametrize("latency", [0.0, 0.015, 0.06])
def test_latency_never_blocks_the_loop_and_skips_stale_rows(latency):
    model = FakeModel(small_spec(), latency_s=latency)
    loop, records, robot = make_loop(model, mode="newest")
    stats = loop.run(max_ticks=60)
    assert stats.ticks == len(records) == len(robot.commands) + UNSENT == 60
    assert [r.source for r in records[:UNSENT]] == ["unknown"] * UNSENT
    check_sourcing(records, model)
    assert sum(stats.sources.values()) == 60
    assert 0 <= stats.runner.holds - stats.sources.get("hold", 0) <= UNSENT  # unsent holds show as unknown
    first_chunk = next(i for i, r in enumerate(records) if r.source == "chunk")
    assert all(
        r.source == "chunk" for r in records[first_chunk:]
    )  # chunks of 32 ticks outlast any latency here
    if latency > 0:
        # the chunk from tick k's observation cannot be ready at tick k: the row used is never index 0,
        # i.e. the rows of ticks that passed while the model ran were skipped, not replayed late
        assert all(r.tick - r.stamps[-1] >= 1 for r in records[first_chunk:])
        assert stats.runner.stale_actions >= stats.runner.inferences > 0
    if latency >= 0.06:
        assert stats.runner.inferences < stats.ticks / 2  # far fewer model calls than ticks: nobody waited
        assert stats.runner.dropped_observations > 0  # the model always took the newest observation


def test_loop_runs_while_the_model_is_blocked():
    gate = threading.Event()
    model = FakeModel(small_spec(), gate=gate)
    loop, records, robot = make_loop(model)
    loop.on_tick = lambda r: records.append(r) or (len(records) == 25 and gate.set())  # open at the end
    try:
        stats = loop.run(max_ticks=25)
    finally:
        gate.set()
    assert stats.ticks == 25 and stats.runner.chunk_actions == 0
    assert stats.sources == {"unknown": UNSENT, "hold": 25 - UNSENT}
    ticks = [r.tick for r in records]  # every slot of the grid was run or counted as missed, in order
    assert ticks[0] == 0 and ticks == sorted(set(ticks))
    assert ticks[-1] == 24 + stats.missed_ticks
    assert all(np.array_equal(c, robot.commands[0]) for c in robot.commands)  # held where it was


def test_stall_of_several_chunks_uses_old_chunks_then_holds_then_recovers():
    spec = small_spec(chunk_size=16)  # 0.32 s per chunk; the stall is 1.4 s, over 4 chunk lengths
    model = FakeModel(spec, latency_s=lambda i, tick: 1.4 if i == 2 else 0.015)
    loop, records, _ = make_loop(model)
    stats = loop.run(max_ticks=110)
    check_sourcing(records, model)
    _, stall_start, stall_end = model.calls[2]
    during = [r for r in records if stall_start < r.start < stall_end]
    slots = (stall_end - stall_start) / PERIOD
    # the loop kept its grid through the stall (it never waited for the model) and ran a good part of
    # the slots; a loaded machine may miss some, which the loop skips and counts
    assert during[-1].tick - during[0].tick >= slots - 3 and len(during) > 0.25 * slots
    assert any(r.source == "chunk" for r in during)  # earlier chunks kept supplying actions
    assert sum(r.source == "hold" for r in during) > 16  # then nothing covered the ticks: reported holds
    assert 0 <= stats.runner.holds - stats.sources["hold"] <= UNSENT
    assert all(r.source == "chunk" for r in records[-10:])  # new chunks after the stall


def test_watchdog_holds_position_when_chunks_stop_and_clears_after():
    model = FakeModel(small_spec(), latency_s=lambda i, tick: 1.0 if i == 2 else 0.01)
    loop, records, _ = make_loop(model, safety=SafetyConfig(action_timeout_s=0.3))
    stats = loop.run(max_ticks=90)
    kinds = [(e.kind, e.reason.split(" for")[0]) for e in stats.safety.events]
    assert ("watchdog_trip", "no new action chunk") in kinds and kinds[-1][0] == "watchdog_clear"
    held = [i for i, r in enumerate(records) if r.source == "watchdog"]
    assert len(held) == stats.safety.watchdog_ticks == stats.sources["watchdog"] > 10
    assert all(np.array_equal(records[i].command, records[held[0]].command) for i in held)  # position held
    assert records[-1].source == "chunk"


def test_watchdog_fires_when_observations_stop():
    robot = CountingRobot(stop_observing_at=15)
    loop, records, _ = make_loop(
        FakeModel(small_spec()), robot=robot, safety=SafetyConfig(observation_timeout_s=0.1)
    )
    stats = loop.run(max_ticks=40)
    assert stats.stale_observations == 40 - 15
    assert stats.safety.watchdog_trips == 1 and "no fresh observation" in stats.safety.events[0].reason
    tripped = [r for r in records if r.source == "watchdog"]
    assert tripped and all(r.tick >= 15 for r in tripped)
    assert all(np.array_equal(r.command, tripped[0].command) for r in tripped)


def test_observe_exceptions_are_counted_and_the_watchdog_holds():
    robot = CountingRobot(stop_observing_at=5)
    robot.raise_when_stopped = True
    loop, records, _ = make_loop(
        FakeModel(small_spec()), robot=robot, safety=SafetyConfig(observation_timeout_s=0.05)
    )
    stats = loop.run(max_ticks=15)
    assert stats.observe_errors == 10 and stats.last_observe_error == "TimeoutError: camera 'top' timed out"
    assert stats.safety.watchdog_trips == 1 and records[-1].source == "watchdog"


def test_model_exception_reaches_the_caller():
    model = FakeModel(small_spec(), latency_s=0.005, fail_at=3)
    loop, _, robot = make_loop(model)
    t0 = time.perf_counter()
    with pytest.raises(PolicyError, match="fake model failure on call 3") as info:
        loop.run(max_ticks=1000)
    assert isinstance(info.value.__cause__, RuntimeError)
    assert len(robot.commands) < 1000 and time.perf_counter() - t0 < 10
    assert loop.runner._thread is None and robot.stops == 1  # the runner was stopped, the robot told
    loop2, _, _ = make_loop(FakeModel(small_spec(), fail_at=0))
    loop2.start(max_ticks=1000)
    with pytest.raises(PolicyError):
        loop2.join(timeout=10)


def test_deadlines_are_drift_free_and_missed_slots_are_skipped():
    robot = CountingRobot(slow_observe={10: 0.075})  # tick 10 overruns by more than three periods
    loop, records, _ = make_loop(FakeModel(small_spec()), robot=robot)
    stats = loop.run(max_ticks=30)
    ticks = [r.tick for r in records]
    assert stats.overruns >= 1 and stats.missed_ticks >= 2
    assert ticks[:11] == list(range(11)) and ticks[11] >= 13  # slots 11, 12 (at least) were skipped
    assert len(ticks) == 30 and ticks[-1] == 29 + stats.missed_ticks
    d0 = records[0].deadline
    for r in records:
        assert r.deadline - d0 == pytest.approx(r.tick * PERIOD, abs=1e-9)  # on the grid, no accumulation
        assert r.start >= r.deadline


def test_background_start_stop():
    loop, records, _ = make_loop(FakeModel(small_spec()))
    loop.start(duration_s=30)
    time.sleep(0.2)
    loop.stop()
    stats = loop.join(timeout=10)
    assert 0 < stats.ticks < 30 * 50 and stats.ticks == len(records)
    assert "period error" in stats.summary()
    loop2, _, _ = make_loop(FakeModel(small_spec()))
    loop2.on_tick = lambda r: r.tick >= 4 and loop2.stop()
    assert loop2.run(duration_s=30).ticks == 5


def test_config_and_mismatch_errors():
    with pytest.raises(ValueError, match="rate_hz=0"):
        ControlConfig(rate_hz=0)
    model = FakeModel(small_spec(action_dim=7))
    with pytest.raises(ValueError, match="outputs 7 actions, the robot takes 14"):
        make_loop(model)
    loop, _, _ = make_loop(FakeModel(small_spec()))
    with pytest.raises(ValueError, match="max_ticks or duration_s"):
        loop.run()


def test_bad_chunks_are_held_through_and_the_loop_goes_on():
    """A NaN chunk and a wrong-shape chunk used to kill the runner and stop the loop commanding."""
    good = FakeModel(small_spec(chunk_size=4), latency_s=0.005)

    def model(model_input):
        chunk = good(model_input)
        if len(good.calls) == 2:
            chunk[1, 3] = np.nan
        elif len(good.calls) == 3:
            chunk = chunk[:, :5]
        return chunk

    model.spec = good.spec
    robot = CountingRobot()
    loop, records, _ = make_loop(model, robot=robot, safety=SafetyConfig(action_timeout_s=0.3))
    stats = loop.run(max_ticks=40)
    assert stats.ticks == 40 and len(robot.commands) == 40 - UNSENT and robot.stops == 1
    assert stats.runner.rejected_chunks == 2 and "contains NaN or inf" not in (
        stats.runner.last_failure or "x"
    )
    assert "shape (4, 5)" in stats.runner.last_failure
    assert all(np.all(np.isfinite(c)) for c in robot.commands)
    assert records[-1].source == "chunk" and stats.runner.inferences > 5
