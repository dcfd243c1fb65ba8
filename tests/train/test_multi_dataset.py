"""Multi-task training: one policy on several datasets, each with its own prompts, cache and
validation episodes; one set of statistics over all; frames drawn in proportion to each dataset's."""

from __future__ import annotations

import bisect
import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from helpers import shallow
from tvfdit.cli import main
from tvfdit.config import ConfigError, get_preset
from tvfdit.data.feature_cache import default_cache_root
from tvfdit.data.lerobot_v3 import LeRobotV3Dataset
from tvfdit.data.stats import array_stats
from tvfdit.models import TVFDiTPolicy
from tvfdit.train.batches import ResumableBatchSampler, build_split
from tvfdit.train.config import get_train_preset
from tvfdit.train.datasets import DatasetSpec, check_compatible
from tvfdit.train.trainer import Trainer, split_stats

CONFIG = shallow(get_preset("tiny"))
RECIPE = get_train_preset("tiny").replace(
    steps=2, batch_size=4, grad_accum=1, val_fraction=0.25, val_every=0, log_every=1, checkpoint_every=0,
    warmup=0,
)  # fmt: skip
CUBE, PEG = "transfer the cube", "insert the peg"
DETAILED = {CUBE: "hand the red cube from the right arm to the left", PEG: "push the red peg into the socket"}
FAST = ["--preset", "tiny", "--weights", "random", "--set", "adapter.layers=1", "--set", "expert.layers=2",
        "--batch-size", "4", "--val-fraction", "0.25", "--val-every", "0", "--no-progress"]  # fmt: skip


def _with_prompts(root: Path, task: str) -> Path:
    """A ``meta/prompts.json`` as ``tvfdit sim record`` writes it (only the variant tests use)."""
    mappings = {"concise": {task: task}, "detailed": {task: DETAILED[task]}}
    (root / "meta" / "prompts.json").write_text(json.dumps({"task": task, "mappings": mappings}))
    return root


@pytest.fixture(scope="module")
def cube(tmp_path_factory, make_dataset) -> Path:
    """4 episodes x 12 frames of one task."""
    return _with_prompts(make_dataset(tmp_path_factory.mktemp("multi") / "cube", task=CUBE), CUBE)


@pytest.fixture(scope="module")
def peg(tmp_path_factory, make_dataset) -> Path:
    """3 episodes x 8 frames of another task, other actions."""
    root = make_dataset(tmp_path_factory.mktemp("multi") / "peg", lengths=(8, 8, 8), seed=2, task=PEG)
    return _with_prompts(root, PEG)


def _specs(*roots: Path, cache=None, prompts=None) -> list[DatasetSpec]:
    return [DatasetSpec(LeRobotV3Dataset(r), (prompts or {}).get(r), cache) for r in roots]


def _split(specs):
    return build_split(
        specs, SimpleNamespace(config=CONFIG), RECIPE.val_fraction, RECIPE.seed, lambda *a: None
    )


def test_a_micro_batch_draws_each_dataset_in_proportion_to_its_training_frames(cube, peg):
    data = _split(_specs(cube, peg))
    sizes = [len(p.train) for p in data.parts]
    assert sizes == [3 * 12, 2 * 8]  # one episode of each held out
    ends = data.train.cumulative_sizes
    sampler = ResumableBatchSampler(len(data.train), 4, seed=0)
    which = lambda i: bisect.bisect_right(ends, i)  # noqa: E731  the dataset of union index i
    drawn = np.array([which(i) for step in range(3000) for i in sampler.batch(step)])
    share = sizes[0] / sum(sizes)
    assert abs((drawn == 0).mean() - share) < 0.01  # 12,000 draws
    epoch = np.array([which(i) for step in range(sampler.per_epoch) for i in sampler.batch(step)])
    assert (epoch == 0).sum() in range(sizes[0] - 3, sizes[0] + 1)  # an epoch drops < 1 batch of the tail
    assert (drawn == 1).mean() > 0.25  # the smaller dataset is drawn too
    # the union's items are each dataset's own (index 36 is the first of the second dataset)
    assert data.train[ends[0]]["prompt"] == PEG and data.train[ends[0] - 1]["prompt"] == CUBE


def test_statistics_are_one_set_over_every_datasets_training_episodes(cube, peg):
    data = _split(_specs(cube, peg))
    actions, states = [], []
    for part in data.parts:
        assert part.val_episodes  # every dataset (every task) is validated
        for ep in part.train_episodes:
            actions.append(part.spec.dataset.episode_column("action", ep))
            states.append(part.spec.dataset.episode_column("observation.state", ep))
    stats, _ = split_stats(data)
    want = array_stats(np.concatenate(actions))
    for k in ("min", "max", "mean", "std", "q01", "q99"):
        assert stats[k] == pytest.approx(want[k].astype(np.float32), rel=1e-6, abs=1e-6), k
    alone, _ = split_stats(_split(_specs(cube)))
    assert not np.allclose(alone["q01"], stats["q01"])  # the second dataset does count
    assert len(data.val) == sum(len(p.val) for p in data.parts) == 12 + 8
    assert data.prompts == sorted([CUBE, PEG])


def test_datasets_of_another_joint_space_or_frame_rate_are_refused(cube, tmp_path, make_dataset):
    narrow = make_dataset(tmp_path / "narrow", lengths=(6, 6), action_dim=10)
    slow = make_dataset(tmp_path / "slow", lengths=(6, 6), fps=25)
    with pytest.raises(ConfigError, match=r"cube and narrow differ in 'action': \(14,\) vs \(10,\) dim"):
        check_compatible(_specs(cube, narrow), ["action"])
    with pytest.raises(ConfigError, match=r"recorded at 50 and 25 fps"):
        check_compatible(_specs(cube, slow), ["action"])
    with pytest.raises(ConfigError, match="given twice"):
        Trainer(RECIPE, CONFIG, _specs(cube, cube), tmp_path / "run", progress=False, log=lambda *a: None)
    with pytest.raises(ConfigError, match="give each DatasetSpec its prompt and cache"):
        Trainer(RECIPE, CONFIG, _specs(cube), tmp_path / "run", prompt="x", progress=False)


def test_cli_trains_one_policy_on_two_datasets_with_their_own_prompts_then_guards_the_list(
    cube, peg, tmp_path, capsys, make_dataset
):
    run = tmp_path / "run"
    both = ["--dataset", str(cube), "--dataset", str(peg)]
    train = [
        "train",
        "--out",
        str(run),
        *FAST,
        "--prompt-variant",
        "detailed",
        "--no-cache",
        "--checkpoint-every",
        "1",
    ]
    assert main([*train, *both, "--steps", "2"]) == 0
    assert "on 52 samples (5 (3 + 2) episodes; val 2 (1 + 1) episodes)" in capsys.readouterr().out
    policy = TVFDiTPolicy.from_pretrained(run / "policy")
    assert policy.trained_prompts == sorted(DETAILED.values())  # eval --task X can take X's prompt
    state = json.loads((run / "checkpoints" / "step-000000002" / "state.json").read_text())
    assert state["dataset"] == [str(cube), str(peg)] and len(state["dataset_signature"]) == 2
    assert state["prompt"] == [{CUBE: DETAILED[CUBE]}, {PEG: DETAILED[PEG]}]
    resume = [*train, "--resume", "--steps", "3"]
    other = make_dataset(tmp_path / "peg", lengths=(8, 8, 8), seed=3, task=PEG)  # same size, other pixels
    _with_prompts(other, PEG)
    for datasets, message in [
        (["--dataset", str(cube)], "--resume: --dataset: run ["),
        # the run's saved options catch another list, another order or another folder first
        (["--dataset", str(peg), "--dataset", str(cube)], "--resume: --dataset: run ["),
        (["--dataset", str(cube), "--dataset", str(other)], "--resume: --dataset: run ["),
    ]:
        assert main([*resume, *datasets]) == 2
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err, err
    assert main([*resume, *both]) == 0  # the run's own list resumes
    assert json.loads((run / "checkpoints" / "step-000000003" / "state.json").read_text())["step"] == 3


def test_cli_refuses_a_cache_count_or_a_joint_space_that_does_not_fit(
    cube, peg, tmp_path, capsys, make_dataset
):
    narrow = make_dataset(tmp_path / "narrow", lengths=(6, 6), action_dim=10)
    base = ["train", "--out", str(tmp_path / "run"), *FAST, "--steps", "1"]
    assert main([*base, "--dataset", str(cube), "--dataset", str(peg), "--cache", str(tmp_path / "c")]) == 2
    assert "--cache is given 1 times for 2 --dataset" in capsys.readouterr().err
    assert main([*base, "--dataset", str(cube), "--dataset", str(narrow), "--no-cache"]) == 2
    assert "predicts 14-dim actions, but the action of" in capsys.readouterr().err  # before anything is built


@pytest.mark.slow
def test_each_dataset_trains_on_its_own_cache_and_half_cached_is_refused(tmp_path, make_dataset, capsys):
    cube = _with_prompts(make_dataset(tmp_path / "cube", lengths=(6, 6, 6), task=CUBE), CUBE)
    peg = _with_prompts(make_dataset(tmp_path / "peg", lengths=(6, 6), seed=2, task=PEG), PEG)
    cache = ["cache", "--preset", "tiny", "--weights", "random", "--prompt-variant", "detailed"]
    train = ["train", "--dataset", str(cube), "--dataset", str(peg), "--out", str(tmp_path / "run"), *FAST,
             "--prompt-variant", "detailed", "--steps", "2", "--checkpoint-every", "0"]  # fmt: skip
    assert main([*cache, "--dataset", str(cube)]) == 0
    assert main(train) == 2
    assert "['cube'] have a feature cache and ['peg'] do not" in capsys.readouterr().err
    assert main([*cache, "--dataset", str(peg)]) == 0  # each cache holds its own dataset's prompts
    capsys.readouterr()
    assert main(train) == 0
    out = capsys.readouterr().out
    for root in (cube, peg):
        assert f"training on the feature cache {default_cache_root(root)}" in out
    assert "cached features" in out
    assert TVFDiTPolicy.from_pretrained(tmp_path / "run" / "policy").trained_prompts == sorted(
        DETAILED.values()
    )


def test_one_dataset_as_a_spec_list_trains_as_the_dataset_itself(cube, tmp_path):
    """The CLI always passes a DatasetSpec list: one of them is the single-dataset run, step for step."""
    recipe = RECIPE
    quiet = {"progress": False, "log": lambda *a: None}
    bare = Trainer(
        recipe, CONFIG, LeRobotV3Dataset(cube), tmp_path / "a", cache=None, prompt=DETAILED, **quiet
    )
    listed = Trainer(
        recipe, CONFIG, [DatasetSpec(LeRobotV3Dataset(cube), DETAILED, None)], tmp_path / "b", **quiet
    )
    assert bare._settings(CONFIG) == listed._settings(CONFIG)  # a resume of either matches the other
    a, b = bare.fit(), listed.fit()
    assert [(r["step"], r["loss"]) for r in a] == [(r["step"], r["loss"]) for r in b]
    assert len({r["loss"] for r in a}) == 2
