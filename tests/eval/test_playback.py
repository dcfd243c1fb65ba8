"""The playback baseline: a recorded episode replayed in its own seed is the recording, joint for joint;
elsewhere it is an ordinary report; datasets and episodes it cannot use are named."""

import json
import shutil

import numpy as np
import pytest

pytest.importorskip("gym_aloha")

from tvfdit.data.errors import DatasetError
from tvfdit.eval.evaluate import EvalConfig
from tvfdit.eval.playback import (
    NotRecordedBySimError,
    load_recorded_episode,
    playback_episodes,
    playback_infer,
    playback_spec,
)

pytestmark = pytest.mark.slow

SEED = 4  # transfer_cube seed 4's expert succeeds (tests/sim/test_record.py); seed 5's fails


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from tvfdit.sim.record import RecordConfig, record_dataset

    out = tmp_path_factory.mktemp("playback") / "ds"
    config = RecordConfig(
        task="transfer_cube", episodes=1, out=out, seed=SEED, image_size=32, cameras=("top",)
    )
    record_dataset(config, progress=False)
    return out


def test_replay_in_the_recorded_seed_is_the_recording(dataset):
    from tvfdit.data import LeRobotV3Dataset
    from tvfdit.eval.rollout import RolloutConfig, rollout
    from tvfdit.runtime.ensemble import EnsembleConfig
    from tvfdit.sim import make_sim

    recorded = load_recorded_episode(dataset, 0)
    assert recorded.seed == SEED and recorded.task == "transfer_cube"
    spec = playback_spec(recorded)
    assert spec.cameras == ("top",) and spec.image_size == (32, 32) and spec.chunk_size == 1
    config = RolloutConfig(prompt="", ensemble=EnsembleConfig(mode="newest"), stop_on_success=False)
    with make_sim("transfer_cube", image_size=32, cameras=("top",)) as sim:
        r = rollout(sim, playback_infer(recorded.actions), spec, config, seed=SEED)
    state = LeRobotV3Dataset(dataset).episode_column("observation.state", 0)
    assert r.qpos.shape == state.shape == (400, 14)
    assert np.abs(r.qpos - state).max() == 0.0  # joint error 0, every joint, every tick
    np.testing.assert_array_equal(r.actions, recorded.actions)  # the safety layer changed nothing
    assert r.success and r.limited == 0 and r.holds == 0


def test_playback_report_in_its_own_seed_and_the_next(dataset, tmp_path):
    report = playback_episodes(
        dataset,
        0,
        EvalConfig(task="transfer_cube", episodes=2, seed=SEED, videos=1),
        tmp_path,
        progress=False,
    )
    assert report["method"] == "playback"
    assert report["playback"] == {"dataset": str(dataset), "episode": 0, "seed": SEED}
    assert report["seeds"] == [SEED, SEED + 1]
    first, other = report["per_episode"]
    assert first["success"] and first["stage"] == "handed over"
    # the cube of seed 5 lies elsewhere: the same joint targets miss it
    assert not other["success"] and other["failure"]
    assert report["successes"] == 1 and sum(report["reward_stages"].values()) == 2
    assert json.loads((tmp_path / "report.json").read_text()) == json.loads(json.dumps(report))
    md = (tmp_path / "report.md").read_text()
    assert f"playback of episode 0 of `{dataset}`, recorded from seed {SEED}" in md and "Wilson" in md
    assert len(report["videos"]) == 1 and (tmp_path / report["videos"][0]).stat().st_size > 1000


def test_a_missing_episode_and_a_foreign_dataset_are_named(dataset, tmp_path):
    with pytest.raises(DatasetError, match=r"episode 3 is not in .*1 episode\(s\) \(0\.\.0\).*--episode K"):
        load_recorded_episode(dataset, 3)
    foreign = tmp_path / "foreign"
    shutil.copytree(dataset, foreign)
    info_path = foreign / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    del info["tvfdit"]
    info_path.write_text(json.dumps(info))
    recorded = load_recorded_episode(foreign, 0)
    assert recorded.seed is None and recorded.task is None and recorded.actions.shape == (400, 14)
    with pytest.raises(NotRecordedBySimError, match=r"not recorded by 'tvfdit sim record'.*--seed S"):
        recorded.require_seed()
    with pytest.raises(NotRecordedBySimError, match="--task T"):
        recorded.require_task()


def test_cli_replays_the_recorded_seed_and_refuses_policy_options(dataset, tmp_path, capsys):
    from tvfdit.cli.app import main

    out = tmp_path / "eval"
    args = ["eval", "--playback", str(dataset), "--episode", "0", "--episodes", "1", "--videos", "0"]
    assert main([*args, "--recorded-seed", "--out", str(out), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["task"] == "transfer_cube" and report["seeds"] == [SEED] and report["successes"] == 1
    assert (out / "report.md").exists()
    assert main([*args, "--prompt", "go"]) == 2
    assert "--prompt: a playback replays recorded actions" in capsys.readouterr().err
    assert main(["eval", "--playback", str(dataset)]) == 2
    assert "needs --episode K" in capsys.readouterr().err
    assert main(["eval", "--episodes", "1"]) == 2
    assert "needs --checkpoint C (a policy) or --playback DATASET" in capsys.readouterr().err
