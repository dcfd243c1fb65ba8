"""The simulated ALOHA robot: protocol shapes, seeding, the BOX_POSE global."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("gym_aloha")

from tvfdit.runtime.robot import Robot
from tvfdit.sim.aloha import AlohaSim, SimConfig, make_sim
from tvfdit.sim.scenes import object_poses

SIZE = 32


def _rollout(sim: AlohaSim, seed: int, steps: int = 3) -> tuple[list[dict], np.ndarray]:
    sim.reset(seed)
    home = np.asarray(sim.description.home, dtype=np.float32)
    obs = [sim.observe()]
    for _ in range(steps):
        sim.act(home)
        obs.append(sim.observe())
    return obs, sim.object_pose(sim.object_names[0])


@pytest.fixture(scope="module")
def cube_sim():
    sim = make_sim("transfer_cube", seed=0, image_size=SIZE)
    yield sim
    sim.close()


def test_protocol_shapes_and_dtypes(cube_sim: AlohaSim) -> None:
    assert isinstance(cube_sim, Robot)
    d = cube_sim.description
    assert d.action_dim == 14 and d.control_hz == 50.0 and d.image_size == (SIZE, SIZE)
    assert d.cameras == ("top", "left_wrist", "right_wrist")
    cube_sim.reset(0)
    obs = cube_sim.observe()
    assert set(obs["images"]) == set(d.cameras)
    for img in obs["images"].values():
        assert img.dtype == np.uint8 and img.shape == (SIZE, SIZE, 3) and img.std() > 0
    assert obs["qpos"].dtype == np.float32 and obs["qpos"].shape == (14,) and obs["tick"] == 1
    np.testing.assert_allclose(obs["qpos"], d.home, atol=1e-3)  # ACT's start pose
    cube_sim.act(np.asarray(d.home, dtype=np.float32))
    assert cube_sim.observe()["tick"] == 2 and cube_sim.tick == 1 and cube_sim.reward in range(5)
    assert cube_sim.observe()["tick"] == 3  # each observation is a new sample, also between steps
    with pytest.raises(ValueError, match=r"\(14,\)"):
        cube_sim.act(np.zeros(16))
    with pytest.raises(ValueError, match="non-finite"):
        cube_sim.act(np.full(14, np.nan))


def test_same_seed_same_episode_different_seed_differs(cube_sim: AlohaSim) -> None:
    a, pose_a = _rollout(cube_sim, 5)
    b, pose_b = _rollout(cube_sim, 5)
    c, pose_c = _rollout(cube_sim, 6)
    np.testing.assert_array_equal(pose_a, pose_b)
    for oa, ob in zip(a, b):
        np.testing.assert_array_equal(oa["qpos"], ob["qpos"])
        for cam in oa["images"]:
            np.testing.assert_array_equal(oa["images"][cam], ob["images"][cam])
    assert not np.allclose(pose_a[:3], pose_c[:3])
    assert any(not np.array_equal(a[0]["images"][cam], c[0]["images"][cam]) for cam in a[0]["images"])


def test_seed_gives_package_sampler_pose() -> None:
    from gym_aloha.utils import sample_insertion_pose

    peg, socket = sample_insertion_pose(3)
    poses = object_poses("insertion", 3)
    np.testing.assert_array_equal(poses["red_peg_joint"], peg)
    np.testing.assert_array_equal(poses["blue_socket_joint"], socket)


def test_box_pose_global_does_not_leak(cube_sim: AlohaSim) -> None:
    from gym_aloha.tasks import sim as gym_sim

    before = list(gym_sim.BOX_POSE)
    other = AlohaSim(SimConfig(task="transfer_cube", cameras=()), seed=11)
    gym_sim.BOX_POSE[0] = np.array([0.9, 0.9, 0.05, 1, 0, 0, 0])  # as gym-aloha's own env would
    try:
        cube_sim.reset(2)
        other.reset(11)
        np.testing.assert_array_equal(
            cube_sim.object_pose("red_box_joint"), object_poses("transfer_cube", 2)["red_box_joint"]
        )
        np.testing.assert_array_equal(
            other.object_pose("red_box_joint"), object_poses("transfer_cube", 11)["red_box_joint"]
        )
        assert gym_sim.BOX_POSE[0][0] == 0.9  # we neither read nor wrote it
    finally:
        gym_sim.BOX_POSE[:] = before
        other.close()


def test_bad_config_names_the_value() -> None:
    with pytest.raises(ValueError, match="unknown sim task 'stack'"):
        SimConfig(task="stack")
    with pytest.raises(ValueError, match="not in the scene"):
        AlohaSim(SimConfig(cameras=("nope",), image_size=(16, 16)))


def test_fovy_parses_and_refuses_bad_values() -> None:
    from tvfdit.sim.aloha import normalize_fovy, parse_fovy

    assert parse_fovy("top=45, angle=60.5") == (("angle", 60.5), ("top", 45.0))
    assert parse_fovy("") == () and normalize_fovy({"top": 30}) == (("top", 30.0),)
    for bad in ("top", "top=wide", "=45", "top=45,top=50"):
        with pytest.raises(ValueError, match=r"CAMERA=DEGREES|twice"):
            parse_fovy(bad)
    with pytest.raises(ValueError, match=r"in \(0, 180\)"):
        normalize_fovy([("top", 180)])


def test_fovy_narrows_the_camera() -> None:
    red = lambda im: int(((im[..., 0] > 150) & (im[..., 1] < 80)).sum())  # noqa: E731  the cube's pixels
    with make_sim("transfer_cube", seed=0, image_size=96, cameras=("top",)) as sim:
        wide = sim.render()["top"]
    with make_sim("transfer_cube", seed=0, image_size=96, cameras=("top",), fovy={"top": 39}) as sim:
        model = sim.physics.model
        assert model.cam_fovy[model.name2id("top", "camera")] == pytest.approx(39.0)
        narrow = sim.render()["top"]
    # tan(19.5 deg) / tan(39 deg) = 0.44: the cube spans 2.3x the pixels each way, ~5x the area
    assert red(wide) >= 2 and 3 * red(wide) <= red(narrow) <= 8 * red(wide)
    with pytest.raises(ValueError, match="not in the scene"):
        AlohaSim(SimConfig(cameras=("top",), image_size=(16, 16), fovy={"nope": 40}))


@pytest.mark.parametrize("task", ["transfer_cube", "tube_cleaning"])
def test_the_scene_camera_names_the_spec_checks_are_the_scenes(task: str) -> None:
    from tvfdit.sim.names import SCENE_CAMERAS
    from tvfdit.sim.render import camera_names
    from tvfdit.sim.scenes import make_environment

    assert sorted(camera_names(make_environment(task).physics.model.ptr)) == sorted(SCENE_CAMERAS)


def test_threaded_rendering_gives_the_serial_images() -> None:
    import threading

    home = None
    images = {}
    for threads in (0, 3):
        with AlohaSim(SimConfig(image_size=(48, 64), render_threads=threads), seed=3) as sim:
            assert sim._renderer.threads == threads
            home = np.asarray(sim.description.home, dtype=np.float32) if home is None else home
            frames = [sim.render()]
            for _ in range(3):
                sim.act(home)
                frames.append(sim.observe()["images"])
            images[threads] = frames
            workers = [w._thread for w in sim._renderer._workers]
            assert len(workers) == threads and all(t in threading.enumerate() for t in workers)
        assert not any(t.is_alive() for t in workers)  # closed and joined
    for serial, threaded in zip(images[0], images[3]):
        assert serial.keys() == threaded.keys()
        for cam in serial:
            assert threaded[cam].shape == (48, 64, 3) and threaded[cam].dtype == np.uint8
            np.testing.assert_array_equal(serial[cam], threaded[cam])
    assert not np.array_equal(images[0][0]["top"], images[0][0]["left_wrist"])


def test_render_threads_are_checked_and_a_closed_renderer_refuses() -> None:
    from tvfdit.sim.render import CameraRenderer, default_render_threads

    assert default_render_threads(1) == 0
    with make_sim("transfer_cube", seed=0, image_size=16, cameras=("top",)) as sim:
        with pytest.raises(ValueError, match="render threads must be >= 0"):
            CameraRenderer(sim.physics, ("top",), (16, 16), threads=-1)
        renderer = CameraRenderer(sim.physics, ("top", "left_wrist"), (16, 16), threads=2)
        renderer.close()
        renderer.close()  # twice is fine
        with pytest.raises(RuntimeError, match="closed"):
            renderer.render(sim.physics)


def test_a_sim_left_open_exits_quietly() -> None:
    """A sim never closed is freed at interpreter exit without an "Exception ignored" traceback."""
    import os
    import subprocess
    import sys

    code = (
        "from tvfdit.sim.aloha import AlohaSim, SimConfig\n"
        "sim = AlohaSim(SimConfig(image_size=(32, 32)), seed=0)\n"
        "sim.render()\n"
        "print('rendered')\n"
    )
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert done.returncode == 0 and "rendered" in done.stdout, done.stderr
    assert "Exception ignored" not in done.stderr and "Traceback" not in done.stderr, done.stderr
