"""The one reader of a checkpoint's metadata: named accessors, and a named error with the fix."""

import json

import numpy as np
import pytest

from tvfdit.config import get_preset
from tvfdit.models.checkpoint_meta import CHECKPOINT_FORMAT, CheckpointMetaError, read_checkpoint_meta


def _checkpoint(path, meta) -> str:
    path.mkdir()
    (path / "config.json").write_text(meta if isinstance(meta, str) else json.dumps(meta))
    return str(path)


def test_accessors_read_what_save_pretrained_writes(tmp_path):
    cfg = get_preset("tiny")
    meta = {
        "format": CHECKPOINT_FORMAT, "version": 1, "encoder_weights": "random", "policy": cfg.to_dict(),
        "text_tower": True, "recorded_with": {"fovy": [["top", 45.0]]}, "trained_prompts": ["pick the cube"],
    }  # fmt: skip
    m = read_checkpoint_meta(_checkpoint(tmp_path / "ckpt", meta))
    assert m.policy_config == cfg and m.preset == "tiny" and m.encoder_weights == "random"
    assert m.text_tower and not m.has_normalization and m.deploy_prompts == []
    assert m.recorded_with == {"fovy": [["top", 45.0]]} and m.trained_prompts == ["pick the cube"]
    assert m.default_prompt == "pick the cube"
    assert m.summary() == {
        "checkpoint": str(tmp_path / "ckpt"),
        "preset": "tiny",
        "encoder_weights": "random",
    }
    bare = read_checkpoint_meta(_checkpoint(tmp_path / "bare", {}))  # not sim data, no prompts
    assert bare.recorded_with == {} and bare.trained_prompts == [] and bare.default_prompt == ""


def test_a_deployment_checkpoints_prompts_come_first(tmp_path):
    from safetensors.numpy import save_file

    path = tmp_path / "deploy"
    _checkpoint(path, {"text_tower": False, "trained_prompts": ["trained"]})
    (path / "normalization.json").write_text("{}")
    save_file(
        {"prompt.0": np.zeros(2)}, str(path / "prompts.safetensors"), metadata={"prompts": '["b", "a"]'}
    )
    m = read_checkpoint_meta(path)
    assert m.deploy_prompts == ["b", "a"] and m.default_prompt == "a" and m.has_normalization


@pytest.mark.parametrize(
    ("meta", "message"),
    [
        (None, r"is not a tvfdit checkpoint: config.json is missing; give the directory"),
        ("{not json", r"config.json cannot be read .*save or copy the checkpoint again"),
        ("[1, 2]", r"holds a list, not the JSON object"),
    ],
)
def test_a_missing_or_damaged_config_is_named(tmp_path, meta, message):
    path = tmp_path / "ckpt"
    if meta is None:
        path.mkdir()
    else:
        _checkpoint(path, meta)
    with pytest.raises(CheckpointMetaError, match=message):
        read_checkpoint_meta(path)


def test_the_policy_config_needs_a_tvfdit_checkpoint_of_a_known_version(tmp_path):
    other = read_checkpoint_meta(_checkpoint(tmp_path / "other", {"format": "timm"}))
    with pytest.raises(CheckpointMetaError, match="not a tvfdit policy checkpoint"):
        other.policy_config  # noqa: B018
    newer = read_checkpoint_meta(_checkpoint(tmp_path / "newer", {"format": CHECKPOINT_FORMAT, "version": 9}))
    with pytest.raises(CheckpointMetaError, match="version 9 is newer than this tvfdit; upgrade"):
        newer.policy_config  # noqa: B018
