import numpy as np
import pytest

from tvfdit.runtime.spec import FrameHistory, ObservationError, PolicySpec, validate_model_input

from .helpers import CAMERAS, SMALL, small_spec


def frame(value: int) -> dict[str, np.ndarray]:
    return {c: np.full((*SMALL, 3), value, np.uint8) for c in CAMERAS}


def stacked_values(history: FrameHistory) -> list[int]:
    return [int(f[0, 0, 0]) for f in FrameHistory.stack(history.snapshot())["top"]]


def test_history_repeats_first_frame_then_uses_stride():
    spec = small_spec(n_frames=3, frame_stride=2)
    assert spec.history_len == 5
    h = FrameHistory(spec)
    h.push(frame(0))
    assert stacked_values(h) == [0, 0, 0]
    for v in range(1, 3):
        h.push(frame(v))
    assert stacked_values(h) == [0, 0, 2]  # t-4, t-2 clamp to the first frame
    for v in range(3, 9):
        h.push(frame(v))
    assert stacked_values(h) == [4, 6, 8]  # frames t-2s, t-s, t
    assert FrameHistory.stack(h.snapshot())["left_wrist"].shape == (3, *SMALL, 3)


def test_history_copies_frames_and_checks_them():
    h = FrameHistory(small_spec(n_frames=2))
    f = frame(1)
    h.push(f)
    f["top"][:] = 9  # a camera driver reusing its buffer must not change the history
    assert stacked_values(h) == [1, 1]
    with pytest.raises(ObservationError, match="lacks camera 'top'"):
        h.push({"left_wrist": f["top"], "right_wrist": f["top"]})
    with pytest.raises(ObservationError, match=r"uint8 \(H, W, 3\) = \(16, 16, 3\)"):
        h.push({c: np.zeros((8, 8, 3), np.uint8) for c in CAMERAS})


def model_input(spec: PolicySpec, **changes):
    obs = {"images": {c: np.zeros((spec.n_frames, *spec.image_size, 3), np.uint8) for c in spec.cameras},
           "prompt": "stack the cups"}  # fmt: skip
    obs.update(changes)
    return obs


def test_validate_model_input_errors_name_the_problem():
    spec = small_spec()
    assert validate_model_input(model_input(spec, tick=3), spec)["tick"] == 3
    with pytest.raises(ObservationError, match="lacks cameras"):
        validate_model_input(model_input(spec, images={}), spec)
    bad = model_input(spec)
    bad["images"]["top"] = bad["images"]["top"].astype(np.float32)
    with pytest.raises(ObservationError, match=r"images\['top'\] is float32"):
        validate_model_input(bad, spec)
    with pytest.raises(ObservationError, match="prompt"):
        validate_model_input(model_input(spec, prompt=3), spec)
    with pytest.raises(ObservationError, match="must be a dict"):
        validate_model_input([1, 2], spec)
    s_spec = small_spec(state_dim=14)
    with pytest.raises(ObservationError, match="state_dim > 0"):
        validate_model_input(model_input(s_spec), s_spec)
    ok = validate_model_input(model_input(s_spec, state=np.zeros(14)), s_spec)
    assert ok["state"].dtype == np.float32


def test_spec_round_trips_through_a_dict_and_validates():
    spec = small_spec(frame_stride=2)
    assert PolicySpec.from_dict({**spec.to_dict(), "unrelated": 1}) == spec
    with pytest.raises(ValueError, match="n_frames=0"):
        small_spec(n_frames=0)


def test_state_and_tick_must_be_finite_and_in_range():
    spec = small_spec(state_dim=3)
    for state in (
        np.array([0.0, 3e38, 0.0], np.float32),
        np.array([0.0, 1e300, 0.0]),
        np.array([np.inf, 0, 0.0]),
    ):
        with pytest.raises(ObservationError, match=r"state'\]\[\d\] = .* not finite or beyond \+-1e\+06"):
            validate_model_input(model_input(spec, state=state), spec)
    ok = validate_model_input(model_input(spec, state=np.array([-1e6, 0.5, 1e6]), tick=2.0), spec)
    assert ok["state"].dtype == np.float32 and ok["tick"] == 2 and isinstance(ok["tick"], int)
    for tick in (1e30, 2**63, 0.5, "3", None, False):
        with pytest.raises(ObservationError, match="observation\\['tick'\\]"):
            validate_model_input(model_input(small_spec(), tick=tick), small_spec())
    with pytest.raises(ObservationError, match="2001 characters"):
        validate_model_input(model_input(small_spec(), prompt="x" * 2001), small_spec())


def test_model_input_errors_share_the_runtime_class():
    from tvfdit.models.inputs import ObservationError as ModelObservationError

    assert issubclass(ModelObservationError, ObservationError)


def test_one_observation_error_for_the_runtime_and_the_model_and_no_torch_to_raise_it():
    import subprocess
    import sys

    from tvfdit.models.inputs import ObservationError as ModelObservationError

    assert ModelObservationError is ObservationError and issubclass(ObservationError, ValueError)
    code = (
        "import sys; sys.modules['torch'] = None; import tvfdit.runtime.spec as s; print(s.ObservationError)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert "tvfdit.errors.ObservationError" in out
