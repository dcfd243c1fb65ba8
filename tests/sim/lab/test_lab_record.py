"""Every lab task records through ``tvfdit sim record`` and reads back through the v3 reader, with each
episode's own prompt (the target hole of ``tube_arrangement_hole``)."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("gym_aloha")

from tvfdit.data import LeRobotV3Dataset, SampleConfig, TrainingSamples
from tvfdit.sim import scenes
from tvfdit.sim.prompts import episode_task, prompt_mapping, prompt_variants
from tvfdit.sim.record import CAMERA_KEYS, RecordConfig, record_dataset

pytestmark = pytest.mark.slow
SIZE = 16


@pytest.mark.parametrize("task", scenes.LAB_TASKS)
def test_a_lab_task_recording_reads_back(task, tmp_path):
    out = tmp_path / "ds"
    config = RecordConfig(task=task, episodes=1, out=out, image_size=SIZE, cameras=("top",), max_attempts=4)
    seed = record_dataset(config, progress=False).kept_seeds[0]
    n = scenes.task_spec(task).episode_len
    ds = LeRobotV3Dataset(out)
    assert ds.fps == 50 and ds.num_episodes == 1 and ds.num_frames == n
    assert ds.camera_keys == [CAMERA_KEYS["top"]]
    frames = ds.frames(CAMERA_KEYS["top"], 0, [0, n - 1])
    assert np.asarray(frames).shape[-3:] == (SIZE, SIZE, 3)
    for key in ("observation.state", "action"):
        column = ds.episode_column(key, 0)
        assert column.shape == (n, 14) and np.isfinite(column).all()
    assert ds.tasks == [episode_task(task, seed)]  # the concise prompt of that episode
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["tvfdit"]["episode_seeds"] == [seed]
    detailed = prompt_mapping(out, "detailed")
    assert detailed == {episode_task(task, seed): prompt_variants(task, seed)["detailed"]}
    samples = TrainingSamples(
        ds, SampleConfig(prompt=detailed, cameras=(("top", CAMERA_KEYS["top"]),)), load_images=False
    )
    assert samples[0]["prompt"] == prompt_variants(task, seed)["detailed"]
