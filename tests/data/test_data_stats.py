"""Statistics: streaming accumulators against numpy, policy statistics, normalisation round trip."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tvfdit.data.lerobot_v3 import LeRobotV3Dataset
from tvfdit.data.stats import FeatureStats, ImageStats, dataset_stats, policy_stats
from tvfdit.data.windows import split_episodes
from tvfdit.normalize import MissingStatisticError, bounds_from_stats, normalize, unnormalize


def test_streaming_feature_stats_equal_numpy():
    rng = np.random.default_rng(0)
    x = rng.normal(3.0, 2.0, size=(1000, 5)) * np.array([1, 10, 0.1, 1e3, 1])
    a, b = FeatureStats(), FeatureStats()
    for chunk in np.array_split(x[:600], 7):
        a.update(chunk)
    for chunk in np.array_split(x[600:], 3):
        b.update(chunk)
    a.merge(b)
    got = a.result()
    np.testing.assert_allclose(got["mean"], x.mean(0), rtol=1e-12)
    np.testing.assert_allclose(got["std"], x.std(0), rtol=1e-6)
    np.testing.assert_array_equal(got["min"], x.min(0))
    np.testing.assert_array_equal(got["max"], x.max(0))
    for name, q in (("q01", 0.01), ("q50", 0.5), ("q99", 0.99)):
        np.testing.assert_allclose(got[name], np.quantile(x.astype(np.float32).astype(np.float64), q, axis=0))
    assert got["count"].tolist() == [1000]


def test_image_stats_equal_numpy():
    rng = np.random.default_rng(1)
    frames = rng.integers(0, 256, size=(7, 9, 11, 3), dtype=np.uint8)
    frames[..., 2] = rng.integers(50, 60, size=(7, 9, 11))
    acc = ImageStats()
    acc.update(frames[:3])
    acc.update(frames[3:])
    got = acc.result()
    px = frames.reshape(-1, 3).astype(np.float64) / 255
    np.testing.assert_allclose(got["mean"].ravel(), px.mean(0), rtol=1e-12)
    np.testing.assert_allclose(got["std"].ravel(), px.std(0), rtol=1e-9)
    np.testing.assert_allclose(got["min"].ravel(), px.min(0))
    np.testing.assert_allclose(got["max"].ravel(), px.max(0))
    for name, q in (("q01", 0.01), ("q10", 0.1), ("q50", 0.5), ("q99", 0.99)):
        np.testing.assert_allclose(got[name].ravel(), np.quantile(px, q, axis=0), rtol=1e-12)
    assert got["mean"].shape == (3, 1, 1) and got["count"].tolist() == [7]


def test_dataset_stats_over_the_training_split(make_v3):
    root, episodes = make_v3(lengths=(12, 20, 7, 9))
    ds = LeRobotV3Dataset(root)
    train, val = split_episodes(ds.episode_indices, 0.25, seed=0)
    stats = policy_stats(dataset_stats(ds, "action", train))
    acts = np.concatenate([episodes[e]["action"] for e in train]).astype(np.float64)
    np.testing.assert_allclose(stats["q01"], np.quantile(acts, 0.01, axis=0), rtol=1e-6)
    np.testing.assert_allclose(stats["std"], acts.std(0), rtol=1e-5)
    np.testing.assert_allclose(stats["max"], acts.max(0), rtol=1e-6)
    assert all(v.shape == (14,) and v.dtype == np.float32 for v in stats.values())
    assert dataset_stats(ds, "action", train)["count"].tolist() == [len(acts)]
    assert dataset_stats(ds)["count"].tolist() == [12 + 20 + 7 + 9] and len(val) == 1


@pytest.mark.parametrize("mode", ["soft_minmax", "quantile"])
def test_normalisation_round_trip(make_v3, mode):
    root, episodes = make_v3()
    stats = policy_stats(LeRobotV3Dataset(root).stats)
    low, high = bounds_from_stats(stats, mode=mode)
    x = torch.from_numpy(np.concatenate([e["action"] for e in episodes]))
    y = normalize(x, low, high)
    if mode == "soft_minmax":
        assert y.min() >= -1 and y.max() <= 1 and y.min() < -0.9 and y.max() > 0.9
    torch.testing.assert_close(unnormalize(y, low, high), x, atol=1e-5, rtol=0)


def test_missing_statistic_is_an_error():
    stats = {"action": {"min": [0.0], "max": [1.0], "mean": [0.5], "std": [0.1], "q01": [0.0]}}
    with pytest.raises(MissingStatisticError, match="q99"):
        policy_stats(stats, "action")
    with pytest.raises(ValueError, match="NaN"):
        policy_stats({k: [np.nan] for k in ("min", "max", "q01", "q99", "mean", "std")})
