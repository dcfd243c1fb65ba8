"""Recording: a short dataset reads back through the v3 reader; an interrupted recording resumes."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("gym_aloha")

from tvfdit.sim.prompts import prompt_mapping, prompt_variants
from tvfdit.sim.record import CAMERA_KEYS, RecordConfig, record_dataset

SIZE = 16
SEED = 4  # transfer_cube seeds 4 and 6 succeed (see test_expert.SEEDS); 5 fails


class _Stop(Exception):
    pass


@pytest.fixture(scope="module")
def resumed(tmp_path_factory):
    """Record 2 episodes, interrupted after the first staged seed, then resumed."""
    out = tmp_path_factory.mktemp("rec") / "ds"
    config = RecordConfig(task="transfer_cube", episodes=2, out=out, seed=SEED, image_size=SIZE)

    def stop(seed: int, kept: bool) -> None:
        raise _Stop

    with pytest.raises(_Stop):
        record_dataset(config, progress=False, on_episode=stop)
    staged = sorted(p.name for p in config.staging.iterdir())
    assert not out.exists() or not any(out.iterdir())
    with pytest.raises(FileExistsError, match="--resume"):
        record_dataset(config, progress=False)
    result = record_dataset(config, resume=True, progress=False)
    return config, result, staged


def test_interrupted_recording_keeps_and_resumes(resumed) -> None:
    config, result, staged = resumed
    assert f"seed_{SEED:08d}.npz" in staged and "manifest.json" in staged
    assert SEED not in result.recorded_seeds  # the finished seed was not run again
    assert len(result.kept_seeds) == 2 and result.kept_seeds[0] == SEED
    assert not config.staging.exists()  # removed once the dataset is written


def test_resume_refuses_other_settings(tmp_path) -> None:
    out = tmp_path / "ds"
    a = RecordConfig(task="transfer_cube", episodes=1, out=out, image_size=SIZE)
    a.staging.mkdir(parents=True)
    (a.staging / "manifest.json").write_text(json.dumps(a.manifest()))
    b = RecordConfig(task="transfer_cube", episodes=1, out=out, image_size=2 * SIZE)
    with pytest.raises(ValueError, match="image_size"):
        record_dataset(b, resume=True, progress=False)
    c = RecordConfig(task="transfer_cube", episodes=1, out=out, image_size=SIZE, fovy={"top": 45})
    with pytest.raises(ValueError, match=r"'fovy': \(\[\], \[\['top', 45.0\]\]\)"):
        record_dataset(c, resume=True, progress=False)


def test_a_recording_that_fails_before_its_first_seed_leaves_no_staging(tmp_path) -> None:
    config = RecordConfig(
        task="transfer_cube", episodes=1, out=tmp_path / "ds", image_size=SIZE, fovy={"nadir": 40}
    )
    with pytest.raises(ValueError, match="'nadir', which is not in the scene"):
        record_dataset(config, progress=False)
    assert not config.staging.exists() and not config.out.exists()
    # a staging folder that holds episodes is kept, whatever fails later
    config.staging.mkdir(parents=True)
    (config.staging / "manifest.json").write_text(json.dumps(config.manifest()))
    (config.staging / "seed_00000000.failed").write_bytes(b"")
    with pytest.raises(ValueError, match="'nadir'"):
        record_dataset(config, resume=True, progress=False)
    assert (config.staging / "seed_00000000.failed").exists()


def test_overwrite_refuses_an_out_that_is_not_a_dataset_before_recording(tmp_path) -> None:
    from tvfdit.data.errors import UnsafeOutputError

    config = RecordConfig(task="transfer_cube", episodes=1, out=tmp_path / "work", image_size=SIZE)
    config.out.mkdir()
    (config.out / "thesis.tex").write_text("keep me")
    with pytest.raises(UnsafeOutputError, match=r"refusing to replace .*work: it holds \['thesis\.tex'\]"):
        record_dataset(config, overwrite=True, progress=False)
    assert (config.out / "thesis.tex").read_text() == "keep me"
    assert not config.staging.exists()  # refused before a seed was recorded


def test_resume_refuses_a_staging_folder_without_the_expert_version(tmp_path) -> None:
    config = RecordConfig(task="transfer_cube", episodes=1, out=tmp_path / "ds", image_size=SIZE)
    config.staging.mkdir(parents=True)
    other = {k: v for k, v in config.manifest().items() if k != "expert_version"}
    (config.staging / "manifest.json").write_text(json.dumps(other))
    with pytest.raises(ValueError, match=r"expert_version.*\(None, 2\)"):
        record_dataset(config, resume=True, progress=False)


def test_dataset_reads_back(resumed) -> None:
    from tvfdit.data import LeRobotV3Dataset, SampleConfig, TrainingSamples

    config, result, _ = resumed
    ds = LeRobotV3Dataset(config.out)
    assert ds.fps == 50 and ds.num_episodes == 2 and ds.num_frames == 800
    assert set(ds.camera_keys) == set(CAMERA_KEYS.values())
    for key in ("observation.state", "action"):
        assert ds.features[key]["shape"] == [14]
    frames = ds.frames("observation.images.cam_high", 0, [0, 399])
    assert np.asarray(frames).shape[-3:] == (SIZE, SIZE, 3)
    actions = ds.episode_column("action", 1)
    assert actions.shape == (400, 14) and np.isfinite(actions).all()
    concise = prompt_variants("transfer_cube")["concise"]
    assert ds.tasks == [concise]
    info = json.loads((config.out / "meta" / "info.json").read_text())
    assert info["tvfdit"]["episode_seeds"] == result.kept_seeds
    detailed = prompt_mapping(config.out, "detailed")
    assert detailed == {concise: prompt_variants("transfer_cube")["detailed"]}
    samples = TrainingSamples(ds, SampleConfig(prompt=detailed), load_images=False)
    assert samples[0]["prompt"] == prompt_variants("transfer_cube")["detailed"]


def test_parallel_recording_gives_the_same_dataset(resumed, tmp_path) -> None:
    """Two worker processes keep the first successful seeds in order, with the same episodes."""
    from tvfdit.data import LeRobotV3Dataset

    config, result, _ = resumed
    par = RecordConfig(task="transfer_cube", episodes=2, out=tmp_path / "ds", seed=SEED, image_size=SIZE)
    got = record_dataset(par, progress=False, workers=2)
    assert got.kept_seeds == result.kept_seeds and got.failed_seeds == result.failed_seeds
    a, b = LeRobotV3Dataset(config.out), LeRobotV3Dataset(par.out)
    for ep in range(2):
        for key in ("action", "observation.state"):
            np.testing.assert_array_equal(a.episode_column(key, ep), b.episode_column(key, ep))
    with pytest.raises(ValueError, match="workers"):
        record_dataset(par, progress=False, overwrite=True, workers=0)


def test_staged_episode_round_trips_exactly(tmp_path) -> None:
    from types import SimpleNamespace

    from tvfdit.sim.record import _load_staged, _stage_episode

    rng = np.random.default_rng(0)
    ep = SimpleNamespace(
        seed=7,
        actions=rng.standard_normal((5, 14)).astype(np.float32),
        states=rng.standard_normal((5, 14)).astype(np.float32),
        rewards=np.array([0, 1, 2, 4, 4], dtype=np.int64),
        images={"top": rng.integers(0, 256, (5, 8, 8, 3), dtype=np.uint8)},
    )
    _stage_episode(tmp_path, ep)
    back = _load_staged(tmp_path, 7)
    assert sorted(back) == ["action", "image.top", "reward", "state"]
    for key, want in (("action", ep.actions), ("state", ep.states), ("reward", ep.rewards)):
        assert back[key].dtype == want.dtype and np.array_equal(back[key], want)
    assert np.array_equal(back["image.top"], ep.images["top"]) and back["image.top"].dtype == np.uint8
    assert not list(tmp_path.glob(".*.tmp*"))  # written atomically: no temporary file left


def test_a_tasks_own_expert_revision_refuses_its_older_staged_episodes(tmp_path) -> None:
    # powder_transfer's demonstrations changed alone (revision 1): its episodes staged under the
    # common version 2 are not resumed, while the other tasks' manifests keep plain 2
    config = RecordConfig(task="powder_transfer", episodes=1, out=tmp_path / "ds", image_size=SIZE)
    assert config.manifest()["expert_version"] == "2.1"
    assert (
        RecordConfig(task="tube_cleaning", episodes=1, out=tmp_path / "t").manifest()["expert_version"] == 2
    )
    config.staging.mkdir(parents=True)
    (config.staging / "manifest.json").write_text(json.dumps({**config.manifest(), "expert_version": 2}))
    with pytest.raises(ValueError, match=r"expert_version.*\(2, '2\.1'\)"):
        record_dataset(config, resume=True, progress=False)


def test_damaged_staged_episodes_are_set_aside_and_their_seeds_recorded_again(tmp_path, caplog) -> None:
    import logging
    import struct
    import zipfile
    from types import SimpleNamespace

    from tvfdit.sim.record import _stage_episode

    config = RecordConfig(task="transfer_cube", episodes=2, out=tmp_path / "ds", seed=SEED, image_size=SIZE)
    config.staging.mkdir(parents=True)
    (config.staging / "manifest.json").write_text(json.dumps(config.manifest()))
    (config.staging / f"seed_{SEED + 1:08d}.failed").write_bytes(b"")
    frames = np.zeros((3, SIZE, SIZE, 3), np.uint8)
    for seed in (SEED, SEED + 2):
        _stage_episode(config.staging, SimpleNamespace(
            seed=seed, actions=np.zeros((3, 14), np.float32), states=np.zeros((3, 14), np.float32),
            rewards=np.zeros(3, np.int64), images={c: frames for c in config.cameras},
        ))  # fmt: skip
    truncated = config.staging / f"seed_{SEED:08d}.npz"
    truncated.write_bytes(truncated.read_bytes()[:100])  # found when the staging folder is opened
    inside = config.staging / f"seed_{SEED + 2:08d}.npz"  # found when read: its zip directory is whole
    with zipfile.ZipFile(inside) as z:
        info = z.getinfo("action.npy")
    raw = bytearray(inside.read_bytes())
    name_len, extra_len = struct.unpack("<HH", raw[info.header_offset + 26 : info.header_offset + 30])
    raw[info.header_offset + 30 + name_len + extra_len + info.compress_size // 2] ^= 0xFF
    inside.write_bytes(bytes(raw))

    with caplog.at_level(logging.WARNING):
        result = record_dataset(config, resume=True, progress=False)
    assert result.kept_seeds == [SEED, SEED + 2] and sorted(result.recorded_seeds) == [SEED, SEED + 2]
    messages = [r.getMessage() for r in caplog.records]
    assert any(str(truncated) in m and "not a whole zip file" in m for m in messages)
    assert any(str(inside) in m and "unreadable" in m for m in messages)
    rejected = tmp_path / "ds.rejected"  # kept once the staging folder is removed
    assert sorted(p.name for p in rejected.iterdir()) == [truncated.name, inside.name]
    assert (rejected / truncated.name).stat().st_size == 100
    from tvfdit.data.lerobot_v3 import LeRobotV3Dataset

    ds = LeRobotV3Dataset(config.out)
    assert ds.num_episodes == 2 and ds.episode(0).length > 3  # recorded again, not the fake
