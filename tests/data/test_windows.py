"""Training samples: frame windows, action chunks, padding, prompts, split, collation."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from tvfdit.config import get_preset
from tvfdit.data.lerobot_v3 import LeRobotV3Dataset
from tvfdit.data.windows import (
    SampleConfig,
    TrainingSamples,
    action_chunk,
    frame_window,
    resize_images,
    split_episodes,
)


def test_frame_window_clamps_at_episode_start():
    assert frame_window(0, 3, 1).tolist() == [0, 0, 0]
    assert frame_window(1, 3, 1).tolist() == [0, 0, 1]
    assert frame_window(5, 3, 1).tolist() == [3, 4, 5]
    assert frame_window(3, 3, 2).tolist() == [0, 1, 3]
    assert frame_window(10, 3, 4).tolist() == [2, 6, 10]
    assert frame_window(7, 1, 5).tolist() == [7]


def test_action_chunk_pads_past_the_end_with_the_last_action():
    acts = np.arange(10, dtype=np.float32)[:, None] * np.ones((1, 2), np.float32)  # (L=10, A=2)
    chunk, pad = action_chunk(acts, 0, 4)
    assert chunk[:, 0].tolist() == [0, 1, 2, 3] and not pad.any()
    chunk, pad = action_chunk(acts, 8, 4)
    assert chunk[:, 0].tolist() == [8, 9, 9, 9]
    assert pad.tolist() == [False, False, True, True]
    chunk, pad = action_chunk(acts, 9, 3)
    assert chunk[:, 1].tolist() == [9, 9, 9] and pad.tolist() == [False, True, True]


def test_samples_at_start_and_end_of_episodes(make_v3):
    root, episodes = make_v3(lengths=(12, 20, 7))
    cfg = SampleConfig(n_frames=3, frame_stride=2, chunk_size=8, state_key="observation.state")
    samples = TrainingSamples(LeRobotV3Dataset(root), cfg)
    assert len(samples) == 39
    assert samples.index[:2].tolist() == [[0, 0], [0, 1]] and samples.index[12].tolist() == [1, 0]

    s = samples[12]  # episode 1, frame 0: all frames clamp to 0
    assert (s["episode_index"], s["frame_index"]) == (1, 0)
    top = episodes[1]["observation.images.cam_high"]
    np.testing.assert_array_equal(s["images"]["top"].numpy(), top[[0, 0, 0]].transpose(0, 3, 1, 2))
    np.testing.assert_array_equal(s["actions"].numpy(), episodes[1]["action"][:8])
    assert not s["action_pad"].any()

    s = samples.sample(2, 5)  # episode 2 (length 7), frame 5: frames 1, 3, 5; actions 5, 6, then padded
    wrist = episodes[2]["observation.images.cam_right_wrist"]
    np.testing.assert_array_equal(s["images"]["right_wrist"].numpy(), wrist[[1, 3, 5]].transpose(0, 3, 1, 2))
    want = episodes[2]["action"][[5, 6, 6, 6, 6, 6, 6, 6]]
    np.testing.assert_array_equal(s["actions"].numpy(), want)
    assert s["action_pad"].tolist() == [False, False] + [True] * 6
    np.testing.assert_array_equal(s["state"].numpy(), episodes[2]["observation.state"][5])
    assert s["prompt"] == "task 0"
    assert s["actions"].dtype == torch.float32 and s["images"]["top"].dtype == torch.uint8


def test_action_chunk_without_images_matches_samples(make_v3):
    root, _ = make_v3()
    samples = TrainingSamples(LeRobotV3Dataset(root), SampleConfig(chunk_size=16))
    light = samples.sample(1, 15, with_images=False)
    assert "images" not in light
    acts, pad = samples.action_chunk(1, 15)
    torch.testing.assert_close(acts, samples[12 + 15]["actions"])
    assert pad.sum().item() == 11  # frames 20..30 are past the end of the 20-frame episode
    no_video = TrainingSamples(samples.dataset, samples.config, load_images=False)
    assert "images" not in no_video[27] and no_video[27]["frame_index"] == 15


def test_prompt_override(make_v3):
    root, _ = make_v3(tasks=("pour", "stir", "pour"))
    ds = LeRobotV3Dataset(root)
    s = TrainingSamples(ds, SampleConfig(prompt="do it"))
    assert {s.prompt(e, 0) for e in range(3)} == {"do it"}
    s = TrainingSamples(ds, SampleConfig(prompt={"pour": "pour the liquid.", "stir": "stir it."}))
    assert [s.prompt(e, 0) for e in range(3)] == ["pour the liquid.", "stir it.", "pour the liquid."]
    with pytest.raises(KeyError, match="stir"):
        TrainingSamples(ds, SampleConfig(prompt={"pour": "pour the liquid."}))


def test_prompts_used_are_those_of_the_selected_episodes(make_v3):
    root, _ = make_v3(tasks=("pour", "stir", "pour"))
    ds = LeRobotV3Dataset(root)
    assert TrainingSamples(ds).prompts_used == ["pour", "stir"]
    assert TrainingSamples(ds, episodes=[0, 2]).prompts_used == ["pour"]
    assert TrainingSamples(ds, SampleConfig(prompt="do it")).prompts_used == ["do it"]
    mapping = {"pour": "pour the liquid.", "stir": "stir it."}
    assert TrainingSamples(ds, SampleConfig(prompt=mapping), episodes=[1]).prompts_used == ["stir it."]


def test_split_is_deterministic_and_disjoint():
    train, val = split_episodes(range(20), val_fraction=0.2, seed=3)
    assert len(val) == 4 and not set(train) & set(val) and sorted(train + val) == list(range(20))
    assert split_episodes(range(20), 0.2, seed=3) == (train, val)
    assert split_episodes(range(20), 0.2, seed=4) != (train, val)
    assert split_episodes([0, 1], 0.01, seed=0)[1] != []  # at least one validation episode
    assert split_episodes(range(5), 0.0) == (list(range(5)), [])


def test_collated_batch_has_the_policy_layout(make_v3):
    root, _ = make_v3()
    policy = get_preset("tiny").replace(image_size=(16, 24), chunk_size=8, state_dim=14)
    samples = TrainingSamples(LeRobotV3Dataset(root), SampleConfig.from_policy(policy), episodes=[0, 2])
    assert len(samples) == 19
    batch = next(
        iter(DataLoader(samples, batch_size=4, shuffle=True, generator=torch.Generator().manual_seed(0)))
    )
    assert set(batch["images"]) == set(policy.cameras)
    assert batch["images"]["top"].shape == (4, policy.n_frames, 3, 16, 24)
    assert batch["images"]["top"].dtype == torch.uint8
    assert batch["actions"].shape == (4, 8, 14) and batch["action_pad"].dtype == torch.bool
    assert batch["state"].shape == (4, 14)
    assert isinstance(batch["prompt"], list) and len(batch["prompt"]) == 4
    assert set(batch["episode_index"].tolist()) <= {0, 2}


def test_resize_images_keeps_constant_images():
    x = torch.full((2, 3, 3, 32, 48), 77, dtype=torch.uint8)
    y = resize_images(x, (16, 20))
    assert y.shape == (2, 3, 3, 16, 20) and y.dtype == torch.uint8 and (y == 77).all()
