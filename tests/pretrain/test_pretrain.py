"""tvfdit.pretrain: frames with kinds and depth, the dense objective, the probe, the weights folder."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from tvfdit.config import ConfigError, get_preset
from tvfdit.pretrain import frames as fr
from tvfdit.pretrain.kinds import KINDS, geom_kind
from tvfdit.pretrain.run import PretrainConfig, run_pretrain
from tvfdit.pretrain.vision import VisionPretrainConfig, dense_targets
from tvfdit.sim.names import TASKS


def test_kinds_name_things_not_roles():
    assert geom_kind("vx300s_left/gripper_link", "vx300s_left/10_left_gripper_finger") == "gripper"
    assert geom_kind("vx300s_right/upper_arm_link", "vx300s_right/3_upper_arm/visual") == "arm"
    assert geom_kind("rack", "rack/hole2/wall3") == "rack hole 3"
    assert geom_kind("tube3", "tube3/cap") == "tube"
    assert geom_kind("powder_bowl", "bowl/floor") == "bowl"
    with pytest.raises(ValueError, match="no kind"):
        geom_kind("mystery", "mystery/geom")


@pytest.mark.parametrize("task", TASKS)
def test_every_geom_of_every_task_has_a_kind(task):
    from tvfdit.pretrain.kinds import geom_kind_table
    from tvfdit.sim import scenes

    table = geom_kind_table(scenes.make_environment(task).physics.model.ptr)
    assert {KINDS[i] for i in table} >= {"table", "arm", "gripper"}


def test_pretraining_seeds_are_disjoint_from_every_evaluation_and_recording_range():
    from tvfdit.demo import DemoConfig
    from tvfdit.eval.evaluate import EvalConfig
    from tvfdit.experiment.spec import ExperimentSpec
    from tvfdit.sim.record import RecordConfig

    starts = {
        "eval": EvalConfig.__dataclass_fields__["seed"].default,
        "demo eval": DemoConfig.__dataclass_fields__["eval_seed"].default,
        "experiment eval": ExperimentSpec.__dataclass_fields__["eval_seed"].default,
        "demo record": DemoConfig.__dataclass_fields__["seed"].default,
        "record": RecordConfig.__dataclass_fields__["seed"].default,
    }
    lo, hi = fr.PRETRAIN_SEED_BASE, fr.PRETRAIN_SEED_BASE + fr.PRETRAIN_SEED_SPAN
    for name, start in starts.items():  # each range generously wide: a million episodes
        assert start + 1_000_000 <= lo or start >= hi, (
            f"{name} seeds from {start} reach the pretraining range"
        )
    ranges = fr.seed_ranges()
    assert ranges["train"][1] <= ranges["heldout"][0] and ranges["heldout"][1] == hi
    cfg = fr.FrameSetConfig(scenes=3)
    train, held = cfg.seeds(), dataclasses.replace(cfg, split="heldout").seeds()
    assert not set(train) & set(held) and min(train) >= lo and max(held) < hi


def test_a_shard_holds_images_kinds_and_depth_of_every_camera_and_pose(tmp_path):
    cfg = fr.FrameSetConfig(image_size=64, scenes=1, poses=2, tasks=("tube_cleaning",), perturbed=1.0)
    root = fr.render_frames(cfg, tmp_path / "frames", progress=False)
    data = fr.load_frames(cfg, root)
    assert data["rgb"].shape == (6, 64, 64, 3) and data["kinds"].shape == (6, 64, 64)
    assert list(data["camera"]) == [0, 1, 2, 0, 1, 2] and data["posed"].all()
    seen = {KINDS[i] for i in np.unique(data["kinds"][data["camera"] == 0])}
    assert {"table", "tube", "brush", "rack"} <= seen  # the top camera sees the scene's objects
    table = data["kinds"] == KINDS.index("table")
    assert 200 < np.median(data["depth"][table]) < 3000  # millimetres
    # resumable: a rerun renders nothing (the shard's bytes stay), other settings are refused
    shard = fr.shard_path(root, "tube_cleaning", cfg.seeds()[0])
    before = shard.stat().st_mtime_ns
    fr.render_frames(cfg, root, progress=False)
    assert shard.stat().st_mtime_ns == before
    with pytest.raises(ConfigError, match="other settings"):
        fr.render_frames(dataclasses.replace(cfg, poses=3), root, progress=False)


def test_the_top_cameras_field_of_view_varies_per_pose_and_shows_the_objects_larger_when_narrow():
    narrow = fr.FrameSetConfig(image_size=64, scenes=1, poses=2, tasks=("transfer_cube",), perturbed=0.0,
                               top_fovy=(40.0, 40.0))  # fmt: skip
    wide = dataclasses.replace(narrow, top_fovy=(80.0, 80.0))
    seed = narrow.seeds()[0]
    a, b = fr.render_scene(narrow, "transfer_cube", seed), fr.render_scene(wide, "transfer_cube", seed)
    top = a["camera"] == 0
    assert np.all(a["fovy"][top] == 40.0) and np.all(b["fovy"][top] == 80.0)
    assert np.all(a["fovy"][~top] == b["fovy"][~top])  # the wrist cameras keep the scene's
    cube = KINDS.index("cube")
    assert (a["kinds"][top] == cube).sum() > 2 * (b["kinds"][top] == cube).sum()  # about 4x the pixels
    with pytest.raises(ConfigError, match="top_fovy"):
        fr.FrameSetConfig(top_fovy=(90.0, 30.0))


def test_dense_targets_put_each_sub_cell_where_its_pixels_are():
    kinds = torch.zeros(1, 32, 32, dtype=torch.uint8)
    kinds[0, 20:24, 4:8] = KINDS.index("tube")  # patch row 1, col 0; sub-cell row 1, col 1 of 4
    depth = torch.full((1, 32, 32), 1000, dtype=torch.int32)
    shares, d, fg = dense_targets(kinds, depth, grid=4)
    assert shares.shape == (1, 4, 16, len(KINDS))
    tube = shares[0, :, :, KINDS.index("tube")]
    assert tube[2, 5] == 1.0 and tube.sum() == 1.0  # patch 2 = (row 1, col 0), cell 5 = (1, 1)
    assert torch.allclose(d[0, 2, 5], torch.tensor(0.0)) and fg[0, 2, 5] == 1 and fg[0, 0, 0] == 0


def _tiny_run(tmp_path, steps=3):
    cfg = PretrainConfig(
        frames=12, heldout_scenes=1, poses=2, tasks=("transfer_cube", "insertion"), towers=("dinov3",),
        vision=VisionPretrainConfig(steps=steps, batch_size=4),
    )  # fmt: skip
    return cfg, run_pretrain(cfg, tmp_path / "weights", tmp_path / "frames", command="test", progress=False)


def test_pretrained_weights_load_through_the_policys_encoders(tmp_path):
    from tvfdit.encoders import VisionLanguageEncoders

    cfg, folder = _tiny_run(tmp_path)
    assert (folder / "dinov3" / "model.safetensors").is_file() and (
        folder / "dinov3" / "config.json"
    ).is_file()
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["config_hash"] == cfg.hash() and manifest["command"] == "test"
    assert manifest["seed_ranges"]["train"][0] == fr.PRETRAIN_SEED_BASE
    assert {"render", "train", "probe", "total"} <= set(manifest["wall_seconds"])
    assert set(manifest["probe"]) == {"random", "pretrained"} and manifest["commit"]

    policy_cfg = (
        get_preset("tiny").with_overrides(['encoder.random_towers=["siglip2"]']).with_weights_dir(folder)
    )
    encoders = VisionLanguageEncoders(policy_cfg.encoder)
    from safetensors.torch import load_file

    trained = load_file(str(folder / "dinov3" / "model.safetensors"))
    loaded = encoders.dinov3.model.state_dict()
    assert all(torch.equal(trained[k], loaded[k]) for k in trained) and set(trained) == set(loaded)
    random = VisionLanguageEncoders(get_preset("tiny").encoder)
    images = torch.randint(0, 255, (2, 3, 112, 112), dtype=torch.uint8)
    assert not torch.allclose(encoders.encode_images(images), random.encode_images(images))

    # a rerun finds the finished folder and leaves it alone
    before = (folder / "manifest.json").stat().st_mtime_ns
    run_pretrain(cfg, folder, tmp_path / "frames", progress=False)
    assert (folder / "manifest.json").stat().st_mtime_ns == before


def test_a_weights_folder_without_a_tower_is_refused_not_replaced_by_random(tmp_path):
    (tmp_path / "dinov3").mkdir()
    with pytest.raises(ConfigError, match=r"holds no siglip2/.*random_towers"):
        get_preset("tiny").with_weights_dir(tmp_path)
    with pytest.raises(ConfigError, match="no such folder"):
        get_preset("tiny").with_weights_dir(tmp_path / "missing")
    cfg = get_preset("tiny").with_overrides(['encoder.random_towers=["siglip2"]']).with_weights_dir(tmp_path)
    assert (
        cfg.encoder.tower_weights("dinov3") == "pretrained"
        and cfg.encoder.tower_weights("siglip2") == "random"
    )
    assert cfg.encoder.dinov3.hub_id == str((tmp_path / "dinov3").resolve())


def test_pretrain_refuses_presets_with_real_weights():
    with pytest.raises(ConfigError, match="shrunk presets"):
        PretrainConfig(preset="paper")


def test_train_and_demo_take_a_weights_folder(tmp_path, capsys):
    from tvfdit.cli import build_parser, main
    from tvfdit.cli.train import _configs
    from tvfdit.demo import DemoConfig, demo_policy_config

    (tmp_path / "dinov3").mkdir()
    argv = ["train", "--dataset", "d", "--out", str(tmp_path / "run"), "--preset", "tiny",
            "--weights", str(tmp_path), "--set", 'encoder.random_towers=["siglip2"]']  # fmt: skip
    from tvfdit.cli.run_options import resolve

    args = build_parser().parse_args(argv)
    resolve(args, args.parser, ("dataset", "out"))  # the defaults, as tvfdit train fills them
    _, policy_cfg, _ = _configs(args)
    assert policy_cfg.encoder.weights == "pretrained"
    assert policy_cfg.encoder.dinov3.hub_id == str((tmp_path / "dinov3").resolve())
    demo = DemoConfig(
        preset="tiny", weights=str(tmp_path), policy_overrides=('encoder.random_towers=["siglip2"]',)
    )
    assert demo_policy_config(demo).encoder.tower_weights("dinov3") == "pretrained"
    # without naming the tower it lacks: one line that says what to do, exit 2
    assert main(argv[:-2]) == 2
    assert "holds no siglip2/" in capsys.readouterr().err


def test_demo_weights_sim_builds_the_weights_as_a_stage_and_keeps_the_missing_towers_random(tmp_path, monkeypatch):
    from tvfdit import demo as demo_mod
    from tvfdit.demo import SIM_WEIGHTS, DemoConfig, demo_policy_config
    from tvfdit.pretrain.run import PretrainConfig

    cfg = DemoConfig(preset="tiny-demo", weights=SIM_WEIGHTS)
    assert demo_policy_config(cfg).encoder.weights == "random"  # checked before the stage ran
    (tmp_path / "dinov3").mkdir()
    built = demo_policy_config(cfg, tmp_path)
    assert built.encoder.tower_weights("dinov3") == "pretrained" and built.encoder.random_towers == ("siglip2",)
    assert built.encoder.dinov3.hub_id == str((tmp_path / "dinov3").resolve())
    # the stage is tvfdit pretrain's own run, at its defaults, whatever small preset shares the ViT
    seen = {}
    monkeypatch.setattr("tvfdit.pretrain.run.run_pretrain", lambda c, **kw: seen.setdefault("cfg", c) and tmp_path)
    assert demo_mod.pretrain_stage("tiny-demo", progress=False, log=lambda *_: None) == tmp_path
    assert seen["cfg"].hash() == PretrainConfig(preset="tiny").hash()  # one set for tiny and tiny-demo
