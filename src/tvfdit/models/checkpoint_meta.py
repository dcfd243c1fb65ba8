"""The one reader of a saved policy's metadata: ``config.json`` (and the prompt list of a deployment
checkpoint), as :meth:`~tvfdit.models.policy.TVFDiTPolicy.save_pretrained` writes them.

``config.json`` holds ``format``, ``version``, ``encoder_weights``, ``policy`` (the
:class:`~tvfdit.config.PolicyConfig` as a dict), ``text_tower`` (False: a deployment checkpoint whose
prompts' text features are in ``prompts.safetensors``), and, when known, ``recorded_with`` (how the
training data was recorded: ``tvfdit sim record``'s settings), ``robot`` (the robot it was trained
for, :mod:`tvfdit.robots.embodiment`) and ``trained_prompts``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tvfdit.config import PolicyConfig

CHECKPOINT_FORMAT = "tvfdit-policy"
CHECKPOINT_VERSION = 1


class CheckpointMetaError(ValueError):
    """A policy checkpoint's ``config.json`` is missing, damaged or not a tvfdit policy's."""


@dataclass(frozen=True)
class CheckpointMeta:
    """What a checkpoint directory says about itself (``data``: its ``config.json``)."""

    path: Path
    data: Mapping[str, Any]

    @property
    def file(self) -> Path:
        return self.path / "config.json"

    @property
    def policy_config(self) -> PolicyConfig:
        """The policy's config; :class:`CheckpointMetaError` unless this is a tvfdit policy checkpoint
        this version of tvfdit can read."""
        fmt, version = self.data.get("format"), int(self.data.get("version", 0))
        if fmt != CHECKPOINT_FORMAT:
            raise CheckpointMetaError(f"{self.file}: not a tvfdit policy checkpoint (format={fmt!r})")
        if version > CHECKPOINT_VERSION:
            raise CheckpointMetaError(
                f"{self.file}: checkpoint version {version} is newer than this tvfdit; upgrade"
            )
        return PolicyConfig.from_dict(self.data["policy"])

    @property
    def preset(self) -> str | None:
        """The preset the policy was built from (its config's ``name``)."""
        return (self.data.get("policy") or {}).get("name")

    @property
    def encoder_weights(self) -> str | None:
        return self.data.get("encoder_weights")

    @property
    def text_tower(self) -> bool:
        """False: a deployment checkpoint, its prompts' text features stored instead of the text tower."""
        return bool(self.data.get("text_tower", True))

    @property
    def has_normalization(self) -> bool:
        return (self.path / "normalization.json").is_file()

    @property
    def recorded_with(self) -> dict[str, Any]:
        """How the training data was recorded (``tvfdit sim record``'s settings; ``{}``: not known)."""
        return dict(self.data.get("recorded_with") or {})

    @property
    def robot(self) -> dict[str, Any] | None:
        """The robot the policy was trained for (:func:`tvfdit.robots.embodiment.robot_record`: name,
        joint names and limits, control rate, cameras); None: the checkpoint does not say."""
        robot = self.data.get("robot")
        return dict(robot) if isinstance(robot, Mapping) and robot.get("name") else None

    @property
    def trained_prompts(self) -> list[str]:
        return list(self.data.get("trained_prompts") or [])

    @property
    def deploy_prompts(self) -> list[str]:
        """The prompts a deployment checkpoint was exported for (``[]`` for a full checkpoint)."""
        file = self.path / "prompts.safetensors"
        if self.text_tower or not file.is_file():
            return []
        from safetensors import safe_open

        with safe_open(str(file), framework="numpy") as f:
            return list(json.loads((f.metadata() or {}).get("prompts", "[]")))

    @property
    def default_prompt(self) -> str:
        """The first prompt the checkpoint was exported (deployment) or trained with, else ``""``."""
        known = sorted(self.deploy_prompts) or self.trained_prompts
        return known[0] if known else ""

    def summary(self) -> dict[str, Any]:
        """The checkpoint as an evaluation report names it."""
        return {"checkpoint": str(self.path), "preset": self.preset, "encoder_weights": self.encoder_weights}


def read_checkpoint_meta(path: str | os.PathLike) -> CheckpointMeta:
    """The metadata of the checkpoint directory ``path``; :class:`CheckpointMetaError` naming the file and
    the fix when ``config.json`` is missing or not a JSON object."""
    path = Path(path)
    file = path / "config.json"
    if not file.is_file():
        raise CheckpointMetaError(
            f"{path} is not a tvfdit checkpoint: {file.name} is missing; give the directory "
            "TVFDiTPolicy.save_pretrained wrote (a training run's <out>/policy)"
        )
    try:
        data = json.loads(file.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise CheckpointMetaError(
            f"{file} cannot be read ({err}); save or copy the checkpoint again"
        ) from err
    if not isinstance(data, dict):
        raise CheckpointMetaError(
            f"{file} holds a {type(data).__name__}, not the JSON object a checkpoint's metadata is; save or "
            "copy the checkpoint again"
        )
    return CheckpointMeta(path, data)
