"""A run directory: a fresh run refuses a used one, --overwrite clears it, a resume refuses changes
and falls back from a damaged checkpoint to the newest intact one."""

from __future__ import annotations

import json
import shutil
import warnings

import pytest

from helpers import shallow
from tvfdit.config import ConfigError, get_preset
from tvfdit.data.errors import MissingFeatureError
from tvfdit.data.lerobot_v3 import LeRobotV3Dataset
from tvfdit.data.windows import ALOHA_CAMERAS
from tvfdit.train import checkpoint as ckpt
from tvfdit.train.checkpoint import CheckpointError, DamagedCheckpointWarning
from tvfdit.train.config import get_train_preset
from tvfdit.train.trainer import Trainer

RECIPE = get_train_preset("tiny").replace(
    steps=4, batch_size=4, grad_accum=1, val_fraction=0.25, val_every=0, log_every=1,
    checkpoint_every=2, keep_checkpoints=2, warmup=0,
)  # fmt: skip
CONFIG = shallow(get_preset("tiny"))


def _trainer(root, run_dir, recipe=RECIPE, cfg=CONFIG, **kw) -> Trainer:
    return Trainer(recipe, cfg, LeRobotV3Dataset(root), run_dir, progress=False, log=lambda *a: None,
                   cache=None, **kw)  # fmt: skip


def _steps(run_dir) -> list[str]:
    return sorted(p.name for p in (run_dir / "checkpoints").iterdir())


@pytest.fixture(scope="module")
def finished(dataset_root, tmp_path_factory):
    """A finished 4-step run: checkpoints at steps 2 and 4, metrics, policy."""
    run = tmp_path_factory.mktemp("finished") / "run"
    _trainer(dataset_root, run).fit()
    assert _steps(run) == ["step-000000002", "step-000000004"]
    return run


@pytest.fixture
def run_dir(finished, tmp_path):
    copy = tmp_path / "run"
    shutil.copytree(finished, copy)
    return copy


# ---------------------------------------------------------------------------------------------- item 3
def test_a_fresh_run_refuses_a_used_run_directory_and_leaves_it_alone(dataset_root, run_dir):
    before = {p.relative_to(run_dir): p.stat().st_mtime_ns for p in run_dir.rglob("*")}
    with pytest.raises(ConfigError, match=r"not empty.*--resume.*--overwrite.*another --out"):
        _trainer(dataset_root, run_dir)
    assert {p.relative_to(run_dir): p.stat().st_mtime_ns for p in run_dir.rglob("*")} == before


def test_overwrite_replaces_the_old_run_whole(dataset_root, run_dir):
    # the old run went to step 4; the new one is shorter, so rotation across both runs would keep the
    # old run's step 4 and delete the new run's checkpoints as they are written
    recipe = RECIPE.replace(steps=2, checkpoint_every=1, keep_checkpoints=2)
    _trainer(dataset_root, run_dir, recipe, overwrite=True).fit()
    assert _steps(run_dir) == ["step-000000001", "step-000000002"]
    steps = [json.loads(ln)["step"] for ln in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert steps == [1, 2]  # only the new run's lines
    state = json.loads((run_dir / "checkpoints" / "step-000000002" / "state.json").read_text())
    assert state["train_config"]["steps"] == 2


def test_overwrite_deletes_nothing_when_the_new_run_cannot_start(dataset_root, run_dir):
    cameras = dict(ALOHA_CAMERAS) | {"top": "observation.images.cam_nowhere"}
    with pytest.raises(MissingFeatureError, match="cam_nowhere"):
        _trainer(dataset_root, run_dir, overwrite=True, cameras=cameras)
    assert _steps(run_dir) == ["step-000000002", "step-000000004"]


def test_overwrite_refuses_a_directory_that_is_not_a_run(dataset_root, run_dir):
    (run_dir / "notes.txt").write_text("mine")
    with pytest.raises(ConfigError, match=r"notes\.txt"):
        _trainer(dataset_root, run_dir, overwrite=True)
    assert (run_dir / "notes.txt").exists() and _steps(run_dir) == ["step-000000002", "step-000000004"]


# ---------------------------------------------------------------------------------------------- item 5
@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"cfg": CONFIG.replace(chunk_size=16)}, r"policy_config\.chunk_size: run 32, now 16"),
        ({"cfg": CONFIG.replace(name="paper")}, r'preset \(policy_config\.name\): run "tiny", now "paper"'),
        ({"prompt": "stack the cubes"}, r'prompt: run null, now "stack the cubes"'),
        ({"recipe": RECIPE.replace(lr=5e-4)}, r"train_config\.lr: run 0\.001, now 0\.0005"),
    ],
)
def test_resume_refuses_changed_settings_and_names_them(dataset_root, run_dir, change, message):
    with pytest.raises(ConfigError, match=message) as err:
        _trainer(dataset_root, run_dir, resume=True, **change)
    assert "--overwrite" in str(err.value) and "another --out" in str(err.value)


def test_resume_refuses_another_dataset_of_the_same_size(dataset_root, other_dataset_root, run_dir):
    other = other_dataset_root
    assert LeRobotV3Dataset(other).num_frames == LeRobotV3Dataset(dataset_root).num_frames
    with pytest.raises(
        ConfigError, match=r"dataset: its files are not the run's \(changed .*cam_high"
    ) as err:
        _trainer(other, run_dir, resume=True)
    assert "--overwrite" in str(err.value)


def test_resume_accepts_the_same_settings_and_a_longer_run(dataset_root, run_dir):
    trainer = _trainer(dataset_root, run_dir, RECIPE.replace(steps=6), resume=True)
    assert trainer.step == 4
    trainer.fit()
    assert _steps(run_dir) == ["step-000000004", "step-000000006"]


# ---------------------------------------------------------------------------------------------- item 4
def _flip_byte(path, offset=-5):
    data = bytearray(path.read_bytes())
    data[offset] ^= 0xFF
    path.write_bytes(bytes(data))


@pytest.mark.parametrize(
    ("damage", "why"),
    [
        (lambda ck: _flip_byte(ck / "trainable.safetensors"), r"trainable\.safetensors does not match"),
        (lambda ck: _flip_byte(ck / "optimizer.safetensors"), r"optimizer\.safetensors does not match"),
        (lambda ck: (ck / "state.json").write_text((ck / "state.json").read_text()[:40]), "not valid JSON"),
        (lambda ck: (ck / "policy" / "model.safetensors").unlink(), r"model\.safetensors is missing"),
    ],
)
def test_resume_skips_a_damaged_newest_checkpoint_with_a_warning(dataset_root, run_dir, damage, why):
    newest = run_dir / "checkpoints" / "step-000000004"
    damage(newest)
    with pytest.warns(
        DamagedCheckpointWarning, match=rf"step-000000004.*{why}.*resuming from .*step-000000002"
    ):
        trainer = _trainer(dataset_root, run_dir, resume=True)
    assert trainer.step == 2


def test_weights_digest_catches_a_flipped_byte_the_file_manifest_misses(dataset_root, run_dir):
    """The trainable weights' digest is checked on its own: a flipped byte whose file hash was
    re-recorded in the manifest is still a damaged checkpoint."""
    newest = run_dir / "checkpoints" / "step-000000004"
    _flip_byte(newest / "trainable.safetensors")
    state = json.loads((newest / "state.json").read_text())
    state["files"]["trainable.safetensors"] = ckpt.file_sha256(newest / "trainable.safetensors")
    (newest / "state.json").write_text(json.dumps(state))
    with pytest.warns(DamagedCheckpointWarning, match="does not match its weights_sha256"):
        assert _trainer(dataset_root, run_dir, resume=True).step == 2


def test_resume_with_every_checkpoint_damaged_names_them_and_the_fix(dataset_root, run_dir):
    for ck in (run_dir / "checkpoints").iterdir():
        (ck / "state.json").write_text("{")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # an error, not a warning and a fresh start
        with pytest.raises(
            CheckpointError, match=r"no intact checkpoint.*step-000000004.*step-000000002.*--overwrite"
        ):
            _trainer(dataset_root, run_dir, resume=True)


def test_resume_accepts_the_same_dataset_copied_elsewhere(dataset_root, run_dir, tmp_path):
    copy = tmp_path / "elsewhere" / "ds"
    shutil.copytree(dataset_root, copy)  # new paths and modification times, the same content
    assert _trainer(copy, run_dir, resume=True).step == 4
