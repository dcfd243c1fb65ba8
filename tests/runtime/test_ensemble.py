import numpy as np
import pytest

from tvfdit.runtime.ensemble import ChunkBuffer, EnsembleConfig, covering, ensemble_action, ensemble_weights


def test_weights_match_hand_computed_values():
    # exp(-0.01 * i) for i = 0, 1, 2 is 1, 0.990050, 0.980199; their sum is 2.970249.
    np.testing.assert_allclose(ensemble_weights(3, 0.01), [0.336672, 0.333322, 0.330006], atol=1e-6)
    # m = ln 2 halves the weight per chunk: 4/7, 2/7, 1/7 (the oldest weighs most, as in ACT).
    np.testing.assert_allclose(ensemble_weights(3, np.log(2)), [4 / 7, 2 / 7, 1 / 7])
    np.testing.assert_allclose(ensemble_weights(4, 0.0), [0.25] * 4)
    assert ensemble_weights(1, 5.0).tolist() == [1.0]
    with pytest.raises(ValueError, match="n >= 1"):
        ensemble_weights(0, 0.01)


def const_chunk(value: float, h: int = 4, a: int = 2) -> np.ndarray:
    return np.full((h, a), value, np.float32)


def test_average_of_covering_chunks_oldest_first():
    # stamps 2, 0, 1 (out of order on purpose); at tick 2 all three cover; weights 4/7, 2/7, 1/7 by age.
    chunks = [(2, const_chunk(30)), (0, const_chunk(10)), (1, const_chunk(20))]
    got = ensemble_action(chunks, 2, EnsembleConfig(m=float(np.log(2))))
    np.testing.assert_allclose(got, [110 / 7] * 2, rtol=1e-6)
    # tick 4: chunk 0 covers 0..3 only, so chunks 1 and 2 remain with weights 2/3, 1/3.
    np.testing.assert_allclose(
        ensemble_action(chunks, 4, EnsembleConfig(m=float(np.log(2)))), [70 / 3] * 2, rtol=1e-6
    )
    # m = 0.01, the paper's weights: 10 * .336672 + 20 * .333322 + 30 * .330006 = 19.933334
    np.testing.assert_allclose(ensemble_action(chunks, 2), [19.933334] * 2, rtol=1e-6)


def test_uses_the_row_of_the_tick_in_each_chunk():
    a = np.arange(8, dtype=np.float32).reshape(4, 2)  # rows [0,1], [2,3], [4,5], [6,7]
    b = 100 + a
    got = ensemble_action([(0, a), (2, b)], 3, EnsembleConfig(m=0.0))
    np.testing.assert_allclose(got, [(6 + 102) / 2, (7 + 103) / 2])


def test_newest_mode_and_no_cover():
    chunks = [(0, const_chunk(1)), (3, const_chunk(2))]
    assert ensemble_action(chunks, 3, EnsembleConfig(mode="newest")).tolist() == [2, 2]
    assert ensemble_action(chunks, 1, EnsembleConfig(mode="newest")).tolist() == [1, 1]
    assert ensemble_action(chunks, 7) is None
    assert ensemble_action([], 0) is None
    assert [s for s, _ in covering(chunks, 3)] == [0, 3]


def test_config_validation_names_the_value():
    with pytest.raises(ValueError, match="mode='avg'"):
        EnsembleConfig(mode="avg")
    with pytest.raises(ValueError, match="m=-1"):
        EnsembleConfig(m=-1)


def test_buffer_skips_actions_already_in_the_past():
    buf = ChunkBuffer(chunk_size=4, action_dim=2)
    assert buf.action(0) is None  # nothing yet: tick 0 executed without a chunk
    assert buf.action(1) is None
    assert buf.add(0, const_chunk(5)) == 2  # rows for ticks 0 and 1 are stale
    got = buf.action(2)
    assert got is not None and got.stamps == (0,) and got.action.tolist() == [5, 5]
    assert buf.add(0, const_chunk(6)) == 3  # arrived after tick 2 ran: ticks 0..2 skipped, tick 3 is left
    assert buf.add(-4, const_chunk(7)) == 4 and buf.stale_chunks == 1  # entirely in the past: dropped
    assert buf.stale_actions == 2 + 3 + 4
    assert buf.action(3).stamps == (0, 0)
    assert buf.action(4) is None  # both chunks ended at tick 3
    assert buf.newest_stamp() is None  # and they were forgotten


def test_buffer_newest_mode_reports_one_stamp_and_rejects_bad_chunks():
    buf = ChunkBuffer(4, 2, EnsembleConfig(mode="newest"))
    buf.add(0, const_chunk(1))
    buf.add(1, const_chunk(2))
    got = buf.action(1)
    assert got.stamps == (1,) and got.action.tolist() == [2, 2]
    with pytest.raises(ValueError, match=r"expected \(H, A\) = \(4, 2\)"):
        buf.add(2, np.zeros((3, 2)))
    with pytest.raises(ValueError, match="NaN"):
        buf.add(2, np.full((4, 2), np.nan))
