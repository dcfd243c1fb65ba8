"""``tvfdit record --robot sim`` end to end: the scripted leader's joints are the actions, the sim's
followers' joints the state, and a rerun appends with the next seeds."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("gym_aloha")

from tvfdit.cli import main
from tvfdit.data.lerobot_v3 import LeRobotV3Dataset
from tvfdit.sim.aloha import AlohaSim, SimConfig
from tvfdit.sim.expert import ScriptedExpert
from tvfdit.sim.prompts import episode_task

TICKS = 15  # 0.3 s episodes


def test_record_sim_two_episodes_then_a_rerun_appends(tmp_path, capsys):
    ds_dir = tmp_path / "ds"
    argv = ["record", "--robot", "sim", "--task", "transfer_cube", "--episodes", "2", "--dataset", str(ds_dir),
            "--no-keys", "--episode-seconds", "0.3", "--image-size", "16", "--no-display", "--seed", "3"]  # fmt: skip
    assert main(argv) == 0
    assert "kept 2 episodes (discarded 0)" in capsys.readouterr().out
    assert main([*argv[:6], "1", *argv[7:]]) == 0  # --episodes 1 more
    assert "now holds 3 episodes" in capsys.readouterr().out

    ds = LeRobotV3Dataset(ds_dir)
    assert ds.num_episodes == 3 and [ds.episode(e).length for e in range(3)] == [TICKS] * 3
    assert ds.frame_task(0, 0) == episode_task("transfer_cube", 3)
    expert = ScriptedExpert("transfer_cube")
    sim = AlohaSim(SimConfig(task="transfer_cube", cameras=()))
    try:
        for ep, seed in enumerate((3, 4, 5)):
            leader, _ = expert.joint_trajectory(seed)
            actions = ds.episode_column("action", ep)
            np.testing.assert_array_equal(actions, leader[:TICKS])  # the leader's joints
            sim.reset(seed)  # the followers' joints: the same commands replayed from the seed's start
            states = []
            for a in actions:
                states.append(sim.qpos)
                sim.act(a)
            np.testing.assert_allclose(
                ds.episode_column("observation.state", ep), np.stack(states), atol=1e-6
            )
    finally:
        sim.close()
    frames = ds.frames("observation.images.cam_high", 2, [0, TICKS - 1])
    assert frames.shape == (2, 16, 16, 3) and frames.std() > 1  # a rendered scene, not a blank


def test_record_sim_refuses_an_unknown_task(tmp_path, capsys):
    argv = ["record", "--robot", "sim", "--task", "transfer_cub", "--episodes", "1", "--dataset", str(tmp_path / "d"), "--no-keys"]  # fmt: skip
    assert main(argv) == 2
    assert "Did you mean 'transfer_cube'?" in capsys.readouterr().err


def test_record_with_keys_needs_a_terminal(tmp_path, capsys, monkeypatch):
    import io

    monkeypatch.setattr("sys.stdin", io.StringIO(""))
    argv = ["record", "--robot", "sim", "--task", "transfer_cube", "--episodes", "1", "--dataset", str(tmp_path / "d"), "--no-display"]  # fmt: skip
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "stdin is not one" in err and "--no-keys" in err
    assert not (tmp_path / "d.staging").exists()  # nothing was recorded: no staging folder left
