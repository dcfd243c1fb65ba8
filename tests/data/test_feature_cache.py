"""Frozen-feature cache: equals the online encoders, resumes, refuses stale encoders."""

from __future__ import annotations

import json
import os

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from tvfdit.config import get_preset
from tvfdit.data.feature_cache import (
    CachedSamples,
    CacheIncompleteError,
    CacheMismatchError,
    FeatureCache,
    build_cache,
    encoder_fingerprint,
    fingerprint_key,
)
from tvfdit.data.lerobot_v3 import LeRobotV3Dataset
from tvfdit.data.stats import dataset_stats, policy_stats
from tvfdit.data.windows import SampleConfig, TrainingSamples
from tvfdit.models import TVFDiTPolicy

LENGTHS = (6, 9)


def _policy(seed: int = 0) -> TVFDiTPolicy:
    torch.manual_seed(seed)
    return TVFDiTPolicy(get_preset("tiny")).eval()


@pytest.fixture
def tiny(make_v3):
    root, _ = make_v3(LENGTHS, tasks=("pick the tube", "insert the brush"))
    ds = LeRobotV3Dataset(root)
    policy = _policy()
    samples = TrainingSamples(ds, SampleConfig.from_policy(policy.config), load_images=True)
    return ds, policy, samples


def _build(samples, policy, root, **kw):
    return build_cache(
        samples, policy.encoders, policy.config, root, progress=False, log=lambda *a: None, **kw
    )


def test_cached_features_equal_online_encoders(tiny, tmp_path):
    _, policy, samples = tiny
    cache = _build(samples, policy, tmp_path / "cache", batch_size=4, compute_dtype="fp32")
    cached = CachedSamples(samples, cache)
    for i in (0, 4, 7, len(samples) - 1):  # window clamped at the start, interior, last episode
        online = samples[i]
        images = {cam: x[None] for cam, x in online["images"].items()}
        want = policy.encode_images(images)[0]  # (T, C, P, Dv)
        got = cached[i]["vision_features"]
        assert got.dtype == torch.float16 and got.shape == want.shape
        torch.testing.assert_close(got.float(), want, rtol=2e-3, atol=2e-3)
        text = policy.encode_prompts([online["prompt"]])[0]
        torch.testing.assert_close(cached[i]["text_features"].float(), text, rtol=2e-3, atol=2e-3)
        torch.testing.assert_close(cached[i]["actions"], online["actions"])


def test_cached_batch_gives_the_online_loss(tiny, tmp_path):
    ds, policy, samples = tiny
    policy.set_normalization(policy_stats(dataset_stats(ds, "action")))
    cached = CachedSamples(samples, _build(samples, policy, tmp_path / "cache", compute_dtype="fp32"))
    idx = [0, 3, 8, 12]
    collate = torch.utils.data.default_collate
    online = collate([samples[i] for i in idx])
    from_cache = collate([cached[i] for i in idx])
    assert "images" not in from_cache and "prompt" not in from_cache
    with torch.no_grad():
        l_online, _ = policy.compute_loss(online, torch.Generator().manual_seed(3))
        l_cached, _ = policy.compute_loss(from_cache, torch.Generator().manual_seed(3))
        l_other, _ = policy.compute_loss(from_cache, torch.Generator().manual_seed(4))
    assert abs(float(l_online) - float(l_cached)) <= 1e-3 * float(l_online)
    assert abs(float(l_other) - float(l_cached)) > 1e-3 * float(l_cached)  # the check can tell them apart


def test_compute_dtype_is_part_of_the_fingerprint(tiny, tmp_path):
    """bf16 features (the deployment dtype on bf16-capable CPUs) never stand in for fp32 ones."""
    _, policy, samples = tiny
    cache = _build(samples, policy, tmp_path / "cache", compute_dtype="bf16")
    assert cache.fingerprint["compute_dtype"] == "bfloat16"
    assert next(policy.encoders.parameters()).dtype == torch.float32  # built on a cast copy
    FeatureCache.open(tmp_path / "cache", policy.encoders, policy.config, samples, compute_dtype="bf16")
    with pytest.raises(CacheMismatchError, match="compute_dtype"):
        FeatureCache.open(tmp_path / "cache", policy.encoders, policy.config, samples, compute_dtype="fp32")
    ref = _build(samples, policy, tmp_path / "fp32", compute_dtype="fp32")
    key = samples.config.cameras[0][1]
    diff = np.abs(cache.vision(key, 0).astype(np.float32) - ref.vision(key, 0).astype(np.float32))
    assert 0 < diff.mean() < 0.05  # bf16 rounding, not different features


def test_interrupted_build_resumes_without_recomputing(tiny, tmp_path):
    _, policy, samples = tiny  # fp32 compute: the counting stand-in encodes with the fp32 encoders
    enc = policy.encoders
    original = enc.encode_images
    calls = []

    def counting(x, fail_at=None):
        calls.append(len(x))
        if fail_at is not None and len(calls) == fail_at:
            raise KeyboardInterrupt("simulated interruption")
        return original(x)

    # units: 2 episodes x 3 cameras; batch 3 -> episode 0 (6 frames) = 2 calls, episode 1 (9) = 3 calls
    enc.encode_images = lambda x: counting(x, fail_at=8)  # dies inside the 4th unit (episode 1, camera 0)
    with pytest.raises(KeyboardInterrupt):
        _build(samples, policy, tmp_path / "cache", batch_size=3, compute_dtype="fp32")
    fp = encoder_fingerprint(enc, policy.config, "fp32")
    unit_dir = tmp_path / "cache" / fingerprint_key(fp) / "vision"
    done = sorted(p.name for p in unit_dir.rglob("episode_*.npy"))
    assert done == ["episode_000000.npy"] * 3
    assert not list(unit_dir.rglob(".*tmp*")), "a partial unit was left behind"

    calls.clear()
    enc.encode_images = lambda x: counting(x)
    cache = _build(samples, policy, tmp_path / "cache", batch_size=3, compute_dtype="fp32")
    assert calls == [3, 3, 3] * 3  # only the three units of episode 1
    calls.clear()
    _build(samples, policy, tmp_path / "cache", batch_size=3, compute_dtype="fp32")
    assert calls == []  # complete: nothing to do

    enc.encode_images = original
    fresh = _build(samples, policy, tmp_path / "fresh", batch_size=5, compute_dtype="fp32")
    for _, key in samples.config.cameras:
        for ep in (0, 1):
            np.testing.assert_array_equal(cache.vision(key, ep), fresh.vision(key, ep))


def test_changed_encoder_weights_are_detected(tiny, tmp_path):
    _, policy, samples = tiny
    _build(samples, policy, tmp_path / "cache")
    FeatureCache.open(tmp_path / "cache", policy.encoders, policy.config, samples)  # same encoders: fine
    other = _policy(seed=1)  # same config, other random encoder weights
    with pytest.raises(CacheMismatchError, match="weights_sha256"):
        FeatureCache.open(tmp_path / "cache", other.encoders, other.config, samples)
    with torch.no_grad():  # one changed weight is enough
        next(iter(policy.encoders.dinov3.parameters())).view(-1)[0] += 1e-3
    with pytest.raises(CacheMismatchError, match="weights_sha256"):
        FeatureCache.open(tmp_path / "cache", policy.encoders, policy.config, samples)


def test_incomplete_cache_and_new_prompts_are_errors(tiny, tmp_path):
    ds, policy, samples = tiny
    cache = _build(samples, policy, tmp_path / "cache")
    next(cache.dir.glob("vision/*/episode_000001.npy")).unlink()
    with pytest.raises(CacheIncompleteError, match="lacks 1 units"):
        FeatureCache.open(tmp_path / "cache", policy.encoders, policy.config, samples)
    _build(samples, policy, tmp_path / "cache")  # completes it
    renamed = TrainingSamples(ds, SampleConfig.from_policy(policy.config, prompt="a new prompt"))
    with pytest.raises(CacheIncompleteError, match="a new prompt"):
        FeatureCache.open(tmp_path / "cache", policy.encoders, policy.config, renamed)


def test_smolvlm_baseline_cannot_be_cached():
    with pytest.raises(ValueError, match="train it online"):
        encoder_fingerprint(None, get_preset("smolvlm2"))


def _reopen(ds, policy, root):
    """Open the cache under ``root`` for the dataset as it is on disk now."""
    now = TrainingSamples(
        LeRobotV3Dataset(ds.root), SampleConfig.from_policy(policy.config), load_images=False
    )
    return FeatureCache.open(root, policy.encoders, policy.config, now)


def _swap(a, b):
    tmp = a.with_name("swap.tmp")
    os.replace(a, tmp)
    os.replace(b, a)
    os.replace(tmp, b)


def test_changed_videos_or_data_are_detected(tiny, tmp_path):
    ds, policy, samples = tiny
    cache = _build(samples, policy, tmp_path / "cache")
    assert _reopen(ds, policy, tmp_path / "cache").dir == cache.dir  # unchanged dataset: reused

    # two cameras' videos swapped: the same frame count, so the reader cannot tell
    left, right = (
        ds.root / f"videos/observation.images.cam_{c}/chunk-000/file-000.mp4"
        for c in ("left_wrist", "right_wrist")
    )
    _swap(left, right)
    with pytest.raises(
        CacheMismatchError,
        match=r"cam_left_wrist/chunk-000/file-000\.mp4 \(.*content.*\).*delete .* run `tvfdit cache` again",
    ):
        _reopen(ds, policy, tmp_path / "cache")
    with pytest.raises(CacheMismatchError, match="the dataset changed"):
        _build(samples, policy, tmp_path / "cache")  # nor does a rebuild mix the two
    _swap(left, right)  # back as they were
    _reopen(ds, policy, tmp_path / "cache")

    # one value of the data rewritten in place
    data = ds.root / "data/chunk-000/file-000.parquet"
    table = pq.read_table(data)
    state = np.stack(table.column("observation.state").to_pylist()).astype(np.float32)
    state[3, 0] += 1
    col = pa.FixedSizeListArray.from_arrays(pa.array(state.ravel()), 14)
    original, signed = data.read_bytes(), data.stat()
    pq.write_table(
        table.set_column(table.schema.get_field_index("observation.state"), "observation.state", col), data
    )
    with pytest.raises(CacheMismatchError, match=r"data/chunk-000/file-000\.parquet \(.*content.*\)"):
        _reopen(ds, policy, tmp_path / "cache")

    # same bytes, new modification time: refused, with the way to re-sign a cache that is still right
    data.write_bytes(original)
    os.utime(data, ns=(signed.st_atime_ns, signed.st_mtime_ns + 10**9))
    with pytest.raises(
        CacheMismatchError,
        match=r"file-000\.parquet \(modification time\)\..*Only modification times changed.*dataset\.json",
    ):
        _reopen(ds, policy, tmp_path / "cache")
    (cache.dir / "dataset.json").unlink()
    _reopen(ds, policy, tmp_path / "cache")
    _reopen(ds, policy, tmp_path / "cache")  # signed anew


def test_a_cache_signed_without_the_files_is_refused(tiny, tmp_path):
    ds, policy, samples = tiny
    cache = _build(samples, policy, tmp_path / "cache")
    path = cache.dir / "dataset.json"
    damaged = {k: v for k, v in json.loads(path.read_text()).items() if k != "files"}
    path.write_text(json.dumps(damaged))
    with pytest.raises(CacheMismatchError, match=r"dataset\.json is not a dataset signature.*Rebuild it"):
        _reopen(ds, policy, tmp_path / "cache")


def test_a_truncated_or_over_long_cache_file_fails_at_open_by_name(tiny, tmp_path):
    from tvfdit.data.feature_cache import CacheDamagedError

    _, policy, samples = tiny
    cache = _build(samples, policy, tmp_path / "cache", compute_dtype="fp32")
    key = samples.config.cameras[0][1]
    unit = cache.dir / "vision" / key / "episode_000001.npy"
    whole = unit.read_bytes()

    def open_cache():
        return FeatureCache.open(
            tmp_path / "cache", policy.encoders, policy.config, samples, compute_dtype="fp32"
        )

    unit.write_bytes(whole[:-100])  # cut short
    with pytest.raises(
        CacheDamagedError,
        match=rf"{unit} is truncated: {len(whole) - 100} bytes, expected {len(whole)}.*tvfdit cache",
    ):
        open_cache()
    unit.write_bytes(whole + b"\0" * 8)
    with pytest.raises(
        CacheDamagedError, match=rf"{unit} is over-long: {len(whole) + 8} bytes, expected {len(whole)}"
    ):
        open_cache()
    unit.write_bytes(whole[:20])  # not even its header
    with pytest.raises(
        CacheDamagedError, match=rf"{unit} has no readable .npy header: 20 bytes, expected {len(whole)}"
    ):
        open_cache()
    text = next((cache.dir / "text").glob("*.npy"))
    unit.write_bytes(whole)
    text.write_bytes(text.read_bytes()[:-2])
    with pytest.raises(CacheDamagedError, match=rf"{text} is truncated.*delete it"):
        open_cache()


def test_temporary_files_of_a_killed_build_are_swept_at_the_next_build(tiny, tmp_path, caplog):
    import logging

    _, policy, samples = tiny
    cache = _build(samples, policy, tmp_path / "cache", compute_dtype="fp32")
    key = samples.config.cameras[0][1]
    dead = 2**22 + 1  # above any Linux pid_max: no such process
    stale = cache.dir / "vision" / key / f".episode_000001.npy.tmp-{dead}"
    live = cache.dir / "vision" / key / f".episode_000002.npy.tmp-{os.getpid()}"  # a writer that runs
    stale_text = cache.dir / "text" / f".abc.npy.tmp-{dead}"
    for p in (stale, live, stale_text):
        p.write_bytes(b"half a unit")
    with caplog.at_level(logging.WARNING, logger="tvfdit.fsio"):
        _build(samples, policy, tmp_path / "cache", compute_dtype="fp32")
    assert not stale.exists() and not stale_text.exists() and live.exists()
    removed = [r.getMessage() for r in caplog.records if r.getMessage().startswith("removed ")]
    assert len(removed) == 2 and any(str(stale) in m for m in removed)
