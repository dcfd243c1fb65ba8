import threading
import time

import numpy as np
import pytest

from tvfdit.runtime.async_runner import AsyncPolicyRunner, PolicyError, RunnerConfig
from tvfdit.runtime.ensemble import EnsembleConfig
from tvfdit.runtime.fakes import FakeModel

from .helpers import CountingRobot, small_spec


def wait_for(cond, timeout=10.0):
    end = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < end, "condition not reached in time"
        time.sleep(0.002)


def test_action_never_waits_and_holds_until_a_chunk_arrives():
    spec, gate = small_spec(), threading.Event()
    model = FakeModel(spec, gate=gate)
    robot = CountingRobot()
    with AsyncPolicyRunner(model, spec) as runner:
        t0 = time.perf_counter()
        for k in range(20):  # the model is blocked the whole time
            runner.observe(k, robot.observe())
            if k == 0:
                wait_for(lambda: runner._pending is None)  # the model thread took tick 0 and blocks on it
            result = runner.action(k)
            assert result.source == "hold" and result.action is None and result.stamps == ()
        assert time.perf_counter() - t0 < 5.0  # 20 ticks while the model never answered
        assert runner.stats().holds == 20 and runner.stats().inferences == 0
        gate.set()
        wait_for(lambda: runner.stats().inferences >= 1)
        # the model took the observation of tick 0, then the newest one (19): 1..18 were replaced
        wait_for(lambda: len(model.calls) == 2)
        assert [c[0] for c in model.calls] == [0, 19]
        assert runner.stats().dropped_observations == 18
        got = runner.action(20)
        assert (
            got.source == "chunk" and got.stamps == (0, 19) and got.action[0] == 20
        )  # row meant for tick 20
        assert runner.stats().stale_actions == 20 + 1  # chunk 0 came after ticks 0..19, chunk 19 after 19


def test_hold_repeats_the_last_chunk_action():
    spec = small_spec(chunk_size=4)
    robot = CountingRobot()
    with AsyncPolicyRunner(
        FakeModel(spec), spec, RunnerConfig(ensemble=EnsembleConfig(mode="newest"))
    ) as runner:
        runner.observe(0, robot.observe())
        wait_for(lambda: runner.has_chunk)
        last = None
        for k in range(6):  # no new observations: chunk 0 covers ticks 0..3
            r = runner.action(k)
            if k < 4:
                assert r.source == "chunk" and r.action[0] == k
                last = r.action
            else:
                assert r.source == "hold" and np.array_equal(r.action, last)
        assert runner.stats().holds == 2


def test_a_model_that_keeps_failing_reaches_the_control_side():
    spec = small_spec()
    robot = CountingRobot()
    runner = AsyncPolicyRunner(FakeModel(spec, fail_at=0), spec, RunnerConfig(max_consecutive_failures=3))
    runner.start()
    for k in range(2):
        runner.observe(k, robot.observe())
        wait_for(lambda k=k: runner.stats().failed_inferences == k + 1)
    assert runner.error is None and runner.action(2).source == "hold"  # two failures: still running
    runner.observe(2, robot.observe())
    wait_for(lambda: runner.error is not None)
    with pytest.raises(PolicyError, match=r"3 model calls in a row failed.*fake model failure") as info:
        runner.action(3)
    assert isinstance(info.value.__cause__, RuntimeError)
    with pytest.raises(PolicyError):
        runner.observe(4, robot.observe())
    assert runner.stop()


class _BadChunks:
    """A model whose chunks are bad on the calls in ``bad`` ({call: kind}) and fine otherwise."""

    def __init__(self, spec, bad):
        self.spec, self.bad, self.n = spec, bad, 0
        self.good = FakeModel(spec)

    def __call__(self, model_input):
        i, self.n = self.n, self.n + 1
        chunk = self.good(model_input)
        kind = self.bad.get(i)
        if kind == "nan":
            chunk[3, 5] = np.nan
        elif kind == "inf":
            chunk[0, 0] = -np.inf
        elif kind == "shape":
            chunk = chunk[:, :7]
        elif kind == "object":
            chunk = {"not": "an array"}
        elif kind == "raise":
            raise ValueError("shape mismatch inside the model")
        return chunk


def test_bad_chunks_are_counted_and_skipped_and_the_runner_goes_on():
    spec = small_spec()
    bad = {0: "nan", 1: "shape", 2: "inf", 3: "object", 4: "raise"}
    runner = AsyncPolicyRunner(_BadChunks(spec, bad), spec, RunnerConfig(max_consecutive_failures=6))
    robot = CountingRobot()
    with runner:
        for k in range(5):
            runner.observe(k, robot.observe())
            wait_for(lambda k=k: runner.stats().rejected_chunks + runner.stats().failed_inferences == k + 1)
            assert not runner.has_chunk and runner.action(k).source == "hold"
        stats = runner.stats()
        assert (stats.rejected_chunks, stats.failed_inferences, stats.inferences) == (4, 1, 0)
        assert "ValueError: shape mismatch inside the model" in stats.last_failure
        runner.observe(5, robot.observe())  # a good chunk: the runner is alive and answers from it
        wait_for(lambda: runner.has_chunk)
        assert runner.action(6).source == "chunk" and runner.action(6).action[0] == 6
        assert runner.error is None and runner.stats().inferences == 1


def test_reset_discards_chunks_in_flight():
    spec, gate = small_spec(), threading.Event()
    robot = CountingRobot()
    with AsyncPolicyRunner(FakeModel(spec, gate=gate), spec) as runner:
        runner.observe(100, robot.observe())
        wait_for(lambda: runner._pending is None)  # the model has taken it
        runner.reset()
        gate.set()
        time.sleep(0.05)
        assert runner.action(100).source == "hold" and not runner.has_chunk


def test_stop_reports_a_model_call_still_running():
    spec, gate = small_spec(), threading.Event()
    runner = AsyncPolicyRunner(FakeModel(spec, gate=gate), spec, RunnerConfig(stop_timeout_s=0.05)).start()
    runner.observe(0, CountingRobot().observe())
    wait_for(lambda: runner._pending is None)
    with pytest.warns(UserWarning, match="still busy"):
        assert runner.stop() is False
    assert runner.busy and runner.join(timeout=0.05) is False  # the call is still held at the gate
    gate.set()
    assert runner.join() is True and not runner.busy  # join() waits for the call to end


def test_stop_and_config_validation():
    spec = small_spec()
    runner = AsyncPolicyRunner(FakeModel(spec), spec).start()
    with pytest.raises(RuntimeError, match="start\\(\\) called twice"):
        runner.start()
    assert runner.stop() and runner.stop()
    with pytest.raises(ValueError, match="stop_timeout_s=0"):
        RunnerConfig(stop_timeout_s=0)
