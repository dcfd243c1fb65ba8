"""Write -> read round trips of our LeRobotDataset v3 writer and reader."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from tvfdit.data.lerobot_v3 import LeRobotV3Dataset
from tvfdit.data.stats import array_stats
from tvfdit.data.windows import ALOHA_CAMERAS

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "lerobot_v3_aloha_small"
CAMS = tuple(key for _, key in ALOHA_CAMERAS)


def test_lossless_round_trip_is_bit_exact(make_v3):
    root, episodes = make_v3(lossless=True, noise=True)
    ds = LeRobotV3Dataset(root)
    assert ds.num_episodes == 3 and ds.num_frames == 39
    assert [ds.episode(e).length for e in ds.episode_indices] == [12, 20, 7]
    for ep, data in enumerate(episodes):
        for key in CAMS:
            got = ds.frames(key, ep, range(len(data[key])))
            np.testing.assert_array_equal(got, data[key])
        np.testing.assert_array_equal(ds.episode_column("action", ep), data["action"])
        np.testing.assert_array_equal(ds.episode_column("observation.state", ep), data["observation.state"])
    assert ds.tasks == ["task 0", "task 1"]
    assert [ds.frame_task(e, 0) for e in range(3)] == ["task 0", "task 1", "task 0"]


def test_random_order_and_repeated_frames(make_v3):
    root, episodes = make_v3(lossless=True)
    ds = LeRobotV3Dataset(root)
    idx = [19, 0, 5, 5, 18, 1]
    np.testing.assert_array_equal(ds.frames(CAMS[1], 1, idx), episodes[1][CAMS[1]][idx])
    streamed = np.stack(list(ds.iter_frames(CAMS[2], 2)))
    np.testing.assert_array_equal(streamed, episodes[2][CAMS[2]])


def test_default_h264_within_codec_tolerance(make_v3):
    root, episodes = make_v3(lossless=False, noise=False)
    ds = LeRobotV3Dataset(root)
    info = json.loads((root / "meta/info.json").read_text())
    assert info["features"][CAMS[0]]["info"]["video.pix_fmt"] == "yuv420p"
    for ep, data in enumerate(episodes):
        got = ds.frames(CAMS[0], ep, range(len(data[CAMS[0]]))).astype(int)
        err = np.abs(got - data[CAMS[0]].astype(int))
        assert err.mean() < 3.0 and err.max() <= 12, (ep, err.mean(), err.max())


def test_several_files_when_size_limits_are_small(make_v3):
    root, episodes = make_v3(lengths=(10, 15, 8, 9), data_files_size_mb=1e-6, video_files_size_mb=1e-6)
    assert len(list((root / "data").rglob("*.parquet"))) == 4
    assert len(list((root / "videos" / CAMS[0]).rglob("*.mp4"))) == 4
    ds = LeRobotV3Dataset(root)
    for ep in range(4):
        assert ds.episode(ep).videos[CAMS[0]].from_timestamp == 0.0
        np.testing.assert_array_equal(ds.frames(CAMS[0], ep, [0, 7]), episodes[ep][CAMS[0]][[0, 7]])
        np.testing.assert_array_equal(ds.episode_column("action", ep), episodes[ep]["action"])


def test_metadata_and_stats(make_v3):
    root, episodes = make_v3()
    ds = LeRobotV3Dataset(root)
    actions = np.concatenate([d["action"] for d in episodes])
    want = array_stats(actions)
    for k in ("min", "max", "mean", "std", "q01", "q99"):
        np.testing.assert_allclose(ds.stats["action"][k], want[k], rtol=1e-12)
    np.testing.assert_allclose(
        ds.stats["action"]["q01"], np.quantile(actions.astype(np.float64), 0.01, axis=0)
    )
    assert ds.stats["action"]["count"].tolist() == [39]
    pixels = np.concatenate([d[CAMS[0]] for d in episodes]).reshape(-1, 3) / 255.0
    np.testing.assert_allclose(ds.stats[CAMS[0]]["mean"].ravel(), pixels.mean(0), rtol=1e-9)
    np.testing.assert_allclose(ds.stats[CAMS[0]]["q50"].ravel(), np.quantile(pixels, 0.5, axis=0), rtol=1e-9)
    episodes_table = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet")
    ep1 = episodes_table.slice(1, 1).to_pylist()[0]
    np.testing.assert_allclose(ep1["stats/action/max"], episodes[1]["action"].max(0))
    assert (ep1["dataset_from_index"], ep1["dataset_to_index"]) == (12, 32)
    assert ep1[f"videos/{CAMS[0]}/from_timestamp"] == 12 / 50
    assert ep1[f"videos/{CAMS[0]}/to_timestamp"] == 32 / 50


def test_layout_matches_lerobot(make_v3):
    """Same keys in info.json, same columns and types in every parquet file, same stats layout."""
    root, _ = make_v3(lossless=False, noise=False, size=(64, 80))
    ours, ref = (json.loads((r / "meta/info.json").read_text()) for r in (root, FIXTURE))
    assert list(ours) == list(ref)
    assert ours["features"].keys() == ref["features"].keys()
    for k, f in ref["features"].items():
        assert ours["features"][k]["dtype"] == f["dtype"] and ours["features"][k]["shape"] == f["shape"]
        if "info" in f:
            assert ours["features"][k]["info"].keys() == f["info"].keys()
    for path in (
        "data/chunk-000/file-000.parquet",
        "meta/episodes/chunk-000/file-000.parquet",
        "meta/tasks.parquet",
    ):
        a, b = pq.read_schema(root / path), pq.read_schema(FIXTURE / path)
        assert a.names == b.names, path
        assert [f.type for f in a] == [f.type for f in b], path
        assert (a.metadata or {}).keys() == (b.metadata or {}).keys(), path
    s_ours, s_ref = (json.loads((r / "meta/stats.json").read_text()) for r in (root, FIXTURE))
    assert s_ours.keys() == s_ref.keys()
    for k in s_ref:
        assert list(s_ours[k]) == list(s_ref[k]), k
        assert np.shape(s_ours[k]["mean"]) == np.shape(s_ref[k]["mean"]), k
