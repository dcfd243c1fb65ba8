"""Corrupt or mismatched datasets raise errors that name the file, episode and frame."""

from __future__ import annotations

import json
import os
import re
import shutil
import stat
from pathlib import Path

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


@pytest.mark.parametrize("bad", [-1, 2, 99])
def test_task_index_outside_the_tasks_table_fails_at_open(make_v3, bad):
    root, _ = make_v3(lengths=(12, 20, 7))  # two tasks: "task 0", "task 1"

    def retask(t):
        idx = np.asarray(t.column("task_index").to_pylist())
        idx[12 + 4] = bad  # episode 1, frame 4
        return t.set_column(t.schema.get_field_index("task_index"), "task_index", pa.array(idx, pa.int64()))

    rewrite_data(root, retask)
    with pytest.raises(DatasetFormatError) as err:
        LeRobotV3Dataset(root)
    msg = str(err.value)
    assert re.search(rf"episode 1, frame 4 has task_index {bad} in .*file-000\.parquet", msg), msg
    assert str(root) in msg and "lists 2 tasks (0..1); re-convert the dataset" in msg and "\n" not in msg


def test_the_reference_fixture_still_opens_with_its_tasks():
    fixture = Path(__file__).resolve().parents[1] / "fixtures" / "lerobot_v3_aloha_small"
    if not fixture.exists():
        pytest.skip("lerobot fixture not available")
    ds = LeRobotV3Dataset(fixture, check_videos=False)
    assert ds.frame_task(3, 0) == "insert the peg into the socket."


def test_not_a_v3_dataset(tmp_path, make_v3):
    with pytest.raises(DatasetFormatError, match=r"info\.json is missing"):
        LeRobotV3Dataset(tmp_path)
    root, _ = make_v3()
    info = json.loads((root / "meta/info.json").read_text())
    info["codebase_version"] = "v2.1"
    (root / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(DatasetFormatError, match=r"v2\.1"):
        LeRobotV3Dataset(root)
    with pytest.raises(DatasetFormatError, match="no such dataset folder"):
        LeRobotV3Dataset(tmp_path / "no" / "such" / "dir")
    with pytest.raises(DatasetFormatError, match="neither an existing directory nor a hub repo id"):
        LeRobotV3Dataset("no-such-name")


def test_hub_download_failure_is_explained(monkeypatch):
    import huggingface_hub

    def offline(*args, **kwargs):
        raise OSError("network is unreachable")

    monkeypatch.setattr(huggingface_hub, "snapshot_download", offline)
    with pytest.raises(DatasetFormatError, match="could not download dataset 'nobody/no-such-dataset'"):
        LeRobotV3Dataset("nobody/no-such-dataset")


def test_a_mistyped_local_path_is_no_such_folder_with_a_did_you_mean(tmp_path, monkeypatch):
    import huggingface_hub

    def no_hub(*args, **kwargs):
        raise AssertionError("a local path was tried as a hub repo id")

    monkeypatch.setattr(huggingface_hub, "snapshot_download", no_hub)
    monkeypatch.chdir(tmp_path)
    (tmp_path / "data" / "my_task").mkdir(parents=True)
    (tmp_path / "data" / "other").mkdir()
    with pytest.raises(DatasetFormatError) as err:
        LeRobotV3Dataset("data/my_tsk")  # 'owner/name'-shaped, but data/ is a folder here
    assert str(err.value).startswith("no such dataset folder 'data/my_tsk'. Did you mean 'data/my_task'?")
    with pytest.raises(
        DatasetFormatError, match=r"no such dataset folder './zzz'\. the current folder holds data\. "
    ):
        LeRobotV3Dataset("./zzz")  # nothing near: the folder's contents are listed


def test_a_mistyped_dataset_path_on_the_cli_is_one_line(tmp_path, monkeypatch, capsys):
    from tvfdit import cli

    monkeypatch.chdir(tmp_path)
    (tmp_path / "data" / "my_task").mkdir(parents=True)
    assert cli.main(["cache", "--dataset", "data/my_tsk", "--preset", "tiny"]) == 2
    err = capsys.readouterr().err.strip()
    assert (
        len(err.splitlines()) == 1 and "no such dataset folder 'data/my_tsk'" in err and "data/my_task" in err
    )


FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "lerobot_v3_aloha_small"
needs_fixture = pytest.mark.skipif(not FIXTURE.exists(), reason="lerobot fixture not available")


def copy_fixture(tmp_path: Path) -> Path:
    """A writable copy of the dataset lerobot 0.6.1 wrote (the original may be read-only)."""
    root = tmp_path / "lerobot"
    shutil.copytree(FIXTURE, root, copy_function=shutil.copyfile)
    for p in [root, *root.rglob("*")]:
        p.chmod(p.stat().st_mode | stat.S_IWUSR)
    return root


@pytest.fixture(params=["ours", pytest.param("lerobot", marks=needs_fixture)])
def any_v3(request, make_v3, tmp_path) -> Path:
    """A dataset from our writer and one from lerobot's own (the fixture), to be damaged."""
    return make_v3()[0] if request.param == "ours" else copy_fixture(tmp_path)


@pytest.mark.parametrize("name", [DATA, "meta/episodes/chunk-000/file-000.parquet", "meta/tasks.parquet"])
def test_truncated_parquet_is_a_format_error(any_v3, name):
    path = any_v3 / name
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(
        DatasetFormatError, match=rf"{re.escape(name)} cannot be read as parquet .*re-download"
    ):
        LeRobotV3Dataset(any_v3)


@pytest.mark.parametrize("name", ["meta/info.json", "meta/stats.json"])
def test_malformed_json_is_a_format_error(any_v3, name):
    path = any_v3 / name
    path.write_text(path.read_text()[:-10])
    with pytest.raises(DatasetFormatError, match=rf"{re.escape(name)} is not valid JSON .*re-download"):
        LeRobotV3Dataset(any_v3)


@pytest.mark.parametrize("key", ["data_path", "video_path"])
@pytest.mark.parametrize("where", ["parent", "absolute"])
def test_path_templates_stay_inside_the_root(any_v3, tmp_path, key, where):
    info_path = any_v3 / "meta/info.json"
    info = json.loads(info_path.read_text())
    outside = tmp_path / "elsewhere"
    template = info[key]
    # a complete copy of the files outside the root: the reader would read them if it followed the path
    for p in any_v3.glob("data/**/*.parquet" if key == "data_path" else "videos/**/*.mp4"):
        dest = outside / p.relative_to(any_v3)
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(p, dest)
    info[key] = (
        os.path.relpath(outside, any_v3) + "/" + template if where == "parent" else f"{outside}/{template}"
    )
    info_path.write_text(json.dumps(info))
    with pytest.raises(
        DatasetFormatError, match=r"info\.json: the path template .* lies outside the dataset root"
    ):
        LeRobotV3Dataset(any_v3)


@needs_fixture
def test_truncated_moov_first_video_fails_at_open(tmp_path):
    """lerobot's MP4s put the header (with the frame count) first: a cut file still claims every frame."""
    root = copy_fixture(tmp_path)
    path = root / "videos/observation.images.cam_high/chunk-000/file-000.mp4"
    path.write_bytes(path.read_bytes()[: int(path.stat().st_size * 0.9)])
    with pytest.raises(
        VideoDecodeError, match=r"cam_high/chunk-000/file-000\.mp4: frame 34 of episode 4 .* does not decode"
    ):
        LeRobotV3Dataset(root)
    ds = LeRobotV3Dataset(copy_fixture(tmp_path / "intact"))  # an intact file passes the same check
    assert ds.frames("observation.images.cam_high", 4, [34]).shape == (1, 64, 80, 3)
