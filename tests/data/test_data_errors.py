"""Corrupt or mismatched datasets raise errors that name the file, episode and frame."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from tvfdit.data.errors import (
    DatasetFormatError,
    LengthMismatchError,
    MissingFeatureError,
    NonFiniteValueError,
    VideoDecodeError,
)
from tvfdit.data.lerobot_v3 import LeRobotV3Dataset
from tvfdit.data.video import VideoEncoding, VideoWriter
from tvfdit.data.windows import SampleConfig, TrainingSamples

DATA = "data/chunk-000/file-000.parquet"
VIDEO = "videos/observation.images.cam_left_wrist/chunk-000/file-000.mp4"


def rewrite_data(root, fn):
    path = root / DATA
    table = pq.read_table(path)
    pq.write_table(fn(table), path)


def test_missing_feature_column(make_v3):
    root, _ = make_v3()
    rewrite_data(root, lambda t: t.drop_columns(["action"]))
    with pytest.raises(MissingFeatureError, match=r"file-000\.parquet lacks columns \['action'\]"):
        LeRobotV3Dataset(root)


def test_missing_camera_or_key_in_the_mapping(make_v3):
    root, _ = make_v3()
    ds = LeRobotV3Dataset(root)
    with pytest.raises(MissingFeatureError, match="cam_low"):
        TrainingSamples(ds, SampleConfig(cameras={"top": "observation.images.cam_low"}))
    with pytest.raises(MissingFeatureError, match="action_key='actions'"):
        TrainingSamples(ds, SampleConfig(action_key="actions"))
    with pytest.raises(MissingFeatureError, match=r"observation\.effort"):
        ds.episode_column("observation.effort", 0)


def test_length_mismatch_between_metadata_and_data(make_v3):
    root, _ = make_v3(lengths=(12, 20, 7))
    rewrite_data(root, lambda t: pa.concat_tables([t.slice(0, 31), t.slice(32)]))  # drop frame 19 of ep 1
    with pytest.raises(
        LengthMismatchError, match=r"episode 1: meta/episodes says 20 frames but .*file-000\.parquet has 19"
    ):
        LeRobotV3Dataset(root)


def test_video_shorter_than_its_episodes(make_v3):
    root, _ = make_v3(lengths=(12, 20, 7))
    writer = VideoWriter(root / VIDEO, 50, 32, 48, VideoEncoding(lossless=True))
    writer.write(np.zeros((30, 32, 48, 3), np.uint8))
    writer.close()
    with pytest.raises(
        LengthMismatchError, match=r"cam_left_wrist.*has 30 frames .* episode 2 ends at 0\.780s"
    ):
        LeRobotV3Dataset(root)


@pytest.mark.parametrize("damage", ["truncate", "garbage"])
def test_undecodable_video(make_v3, damage):
    root, _ = make_v3()
    path = root / VIDEO
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 2] if damage == "truncate" else b"\x00not a video" * 100)
    with pytest.raises(VideoDecodeError, match=r"cam_left_wrist/chunk-000/file-000\.mp4"):
        LeRobotV3Dataset(root)
    ds = LeRobotV3Dataset(root, check_videos=False)  # the error then comes when a frame is read
    with pytest.raises(VideoDecodeError, match=r"file-000\.mp4.*episode 1, frames \[3\]"):
        ds.frames("observation.images.cam_left_wrist", 1, [3])


def test_nan_in_actions(make_v3):
    root, _ = make_v3(lengths=(12, 20, 7))

    def poison(t):
        acts = np.stack(t.column("action").to_pylist()).astype(np.float32)
        acts[12 + 3, 5] = np.nan
        col = pa.FixedSizeListArray.from_arrays(pa.array(acts.ravel()), 14)
        return t.set_column(t.schema.get_field_index("action"), "action", col)

    rewrite_data(root, poison)
    with pytest.raises(
        NonFiniteValueError, match=r"'action' has NaN/inf at episode 1, frame 3 in .*file-000\.parquet"
    ):
        LeRobotV3Dataset(root)


def test_not_a_v3_dataset(tmp_path, make_v3):
    with pytest.raises(DatasetFormatError, match=r"info\.json is missing"):
        LeRobotV3Dataset(tmp_path)
    root, _ = make_v3()
    info = json.loads((root / "meta/info.json").read_text())
    info["codebase_version"] = "v2.1"
    (root / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(DatasetFormatError, match=r"v2\.1"):
        LeRobotV3Dataset(root)
    with pytest.raises(DatasetFormatError, match="neither an existing directory nor a hub repo id"):
        LeRobotV3Dataset(tmp_path / "no" / "such" / "dir")


def test_hub_download_failure_is_explained(monkeypatch):
    import huggingface_hub

    def offline(*args, **kwargs):
        raise OSError("network is unreachable")

    monkeypatch.setattr(huggingface_hub, "snapshot_download", offline)
    with pytest.raises(DatasetFormatError, match="could not download dataset 'nobody/no-such-dataset'"):
        LeRobotV3Dataset("nobody/no-such-dataset")
