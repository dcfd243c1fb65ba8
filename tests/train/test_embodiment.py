"""A checkpoint knows its robot: the trainer records the dataset's robot, `check_robot` refuses the
checkpoint on another robot (unless a cross-embodiment run is asked for), and an old checkpoint that
records none gives a warning, not a crash."""

from __future__ import annotations

import json

import pytest

from tvfdit import cli
from tvfdit.config import get_preset
from tvfdit.data.lerobot_v3 import LeRobotV3Dataset
from tvfdit.models.checkpoint_meta import read_checkpoint_meta
from tvfdit.robots.cobotmagic.piper import piper_description
from tvfdit.robots.embodiment import EmbodimentError, UnknownEmbodimentWarning, check_robot, dataset_robot
from tvfdit.runtime.robot import aloha_description
from tvfdit.train.trainer import Trainer


@pytest.fixture(scope="module")
def aloha_checkpoint(dataset_root, tmp_path_factory):
    """A tiny policy trained two steps on an ALOHA dataset (robot_type "aloha", as `tvfdit sim record`
    writes it)."""
    from tvfdit.train.config import get_train_preset

    recipe = get_train_preset("tiny").replace(
        steps=2, batch_size=2, grad_accum=1, val_fraction=0.0, val_every=0, checkpoint_every=0, warmup=0
    )
    run = tmp_path_factory.mktemp("embodiment") / "run"
    Trainer(recipe, get_preset("tiny"), LeRobotV3Dataset(dataset_root), run, progress=False,
            log=lambda *a: None).fit()  # fmt: skip
    return run / "policy"


def test_the_checkpoint_records_the_robot_of_its_dataset(aloha_checkpoint):
    robot = read_checkpoint_meta(aloha_checkpoint).robot
    assert robot["name"] == "aloha"
    assert robot["joint_names"] == list(aloha_description().joint_names)
    assert robot["control_hz"] == 50.0 and robot["cameras"] == ["top", "left_wrist", "right_wrist"]


def test_an_aloha_checkpoint_is_refused_on_the_cobotmagic(aloha_checkpoint):
    meta = read_checkpoint_meta(aloha_checkpoint)
    with pytest.raises(EmbodimentError) as err:
        check_robot(meta, piper_description())
    message = str(err.value)
    assert "\n" not in message
    assert "'aloha'" in message and "'cobotmagic'" in message and "--cross-embodiment" in message


def test_cross_embodiment_on_purpose_is_accepted_and_says_how_they_differ(aloha_checkpoint):
    meta = read_checkpoint_meta(aloha_checkpoint)
    differences = check_robot(meta, piper_description(), allow_cross_embodiment=True)
    assert differences and "robot 'aloha', not 'cobotmagic'" in differences[0]
    assert check_robot(meta, aloha_description()) == []  # its own robot: nothing to say


def test_other_joint_limits_under_the_same_name_are_refused(aloha_checkpoint):
    from dataclasses import replace

    d = aloha_description()
    narrower = replace(d, joint_high=(*d.joint_high[:-1], 0.5))  # the right gripper opens half as far
    with pytest.raises(EmbodimentError, match=r"joint_high of \['right_gripper'\] differ"):
        check_robot(read_checkpoint_meta(aloha_checkpoint), narrower)


def test_an_old_checkpoint_without_the_robot_warns_and_is_not_refused(aloha_checkpoint, tmp_path):
    import shutil

    old = tmp_path / "old"
    shutil.copytree(aloha_checkpoint, old)
    config = json.loads((old / "config.json").read_text())
    del config["robot"]
    (old / "config.json").write_text(json.dumps(config))
    with pytest.warns(UnknownEmbodimentWarning, match="does not record the robot.*'cobotmagic'"):
        assert check_robot(read_checkpoint_meta(old), piper_description()) == []


def test_tvfdit_run_refuses_the_checkpoint_on_another_robot_in_one_line(
    aloha_checkpoint, monkeypatch, capsys
):
    """`tvfdit run` checks the robot it brought up (here the stand-in, described as a CobotMagic)."""
    import tvfdit.cli.run as run_cli
    from tvfdit.runtime.robot import KinematicSimRobot

    made = []

    def cobotmagic_stand_in(args, spec):
        robot = KinematicSimRobot(piper_description(cameras=spec.cameras, image_size=spec.image_size))
        robot.close = lambda: made.append("closed")
        return robot

    monkeypatch.setattr(run_cli, "_make_robot", cobotmagic_stand_in)
    args = [
        "run",
        "--checkpoint",
        str(aloha_checkpoint),
        "--seconds",
        "0.2",
        "--device",
        "cpu",
        "--threads",
        "1",
    ]
    assert cli.main(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "'aloha'" in err and "--cross-embodiment" in err
    assert made == ["closed"]  # the robot is closed
    assert cli.main([*args, "--cross-embodiment"]) == 0
    assert (
        "cross-embodiment run (--cross-embodiment): robot 'aloha', not 'cobotmagic'"
        in capsys.readouterr().out
    )


def test_a_dataset_names_its_robot_by_robot_type():
    assert dataset_robot({"robot_type": "cobotmagic", "fps": 30})["joint_names"][0] == "left_joint1"
    assert dataset_robot({"robot_type": "cobotmagic", "fps": 30})["control_hz"] == 30.0
    other = {"robot_type": "koch", "fps": 30, "features": {"action": {"names": ["a", "b"]}}}
    assert dataset_robot(other) == {"name": "koch", "control_hz": 30.0, "joint_names": ["a", "b"]}
    assert dataset_robot({"fps": 30}) is None
