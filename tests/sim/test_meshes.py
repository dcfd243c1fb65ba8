"""Light visual meshes: vertex clustering by hand, the same physics, fewer triangles, near-equal images."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("gym_aloha")

from tvfdit.sim.aloha import AlohaSim, SimConfig
from tvfdit.sim.meshes import HIDDEN_GROUP, box_mesh, cluster_vertices, drawn_faces


def test_cluster_vertices_by_hand() -> None:
    # a unit square of two triangles, and a sliver whose two near corners share one cell
    verts = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [2.0, 0, 0], [2.1, 0.05, 0], [2.5, 1, 0]])
    faces = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6]])
    v, f = cluster_vertices(verts, faces, cell=0.5)
    # 4 and 5 share the cell [2, 2.5) x [0, 0.5): their mean replaces both, the sliver collapses
    np.testing.assert_allclose(v[f], verts[faces[:2]])  # the square's corners, order and winding kept
    assert len(v) == 4  # the vertices no face uses are dropped
    v, f = cluster_vertices(verts, faces, cell=1e-3)  # a fine grid changes nothing
    np.testing.assert_allclose(v[f], verts[faces])
    assert f.dtype == np.int32 and len(v) == len(verts)
    v, f = cluster_vertices(verts, faces, cell=10.0)  # one cell: nothing is left
    assert f.shape == (0, 3)
    dup = np.array([[0, 1, 2], [1, 2, 0], [0, 2, 3]])  # the same triangle twice (rotated)
    v, f = cluster_vertices(verts, dup, cell=1e-3)
    np.testing.assert_allclose(v[f], verts[[[0, 1, 2], [0, 2, 3]]])
    with pytest.raises(ValueError, match="cell=0"):
        cluster_vertices(verts, faces, cell=0)


def test_box_mesh_by_hand() -> None:
    # a 2 x 4 x 6 box at the origin, and the same turned 90 degrees about z and moved
    turn = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    verts, faces = box_mesh([[1, 2, 3], [1, 2, 3]], [[0, 0, 0], [10, 0, 0]], [np.eye(3), turn])
    assert verts.shape == (48, 3) and faces.shape == (24, 3) and faces.dtype == np.int32
    a, b = verts[:24], verts[24:]
    np.testing.assert_allclose(a.min(0), [-1, -2, -3]), np.testing.assert_allclose(a.max(0), [1, 2, 3])
    np.testing.assert_allclose(b.min(0), [8, -1, -3]), np.testing.assert_allclose(b.max(0), [12, 1, 3])
    tri = verts[faces]  # (24, 3, 3)
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    centre = np.repeat([[0, 0, 0], [10, 0, 0]], 12, axis=0)
    outward = tri.mean(1) - centre
    assert (np.einsum("ij,ij->i", normal, outward) > 0).all()  # counter-clockwise seen from outside
    # each triangle's normal is one of its box's axes: flat faces; twice a box's area per axis pair
    unit = normal / np.linalg.norm(normal, axis=1, keepdims=True)
    assert np.allclose(np.abs(unit).max(1), 1.0)
    area = 0.5 * np.linalg.norm(normal, axis=1)[:12].sum()
    assert area == pytest.approx(2 * (2 * 4 + 2 * 6 + 4 * 6))
    assert len(np.unique(faces)) == 48  # every face its own four vertices


def test_small_boxes_of_a_body_are_drawn_as_one_mesh() -> None:
    import mujoco

    sim = AlohaSim(SimConfig("tube_arrangement", cameras=()), seed=0)
    try:
        m, d = sim.physics.model.ptr, sim.physics.data.ptr
        ring = [m.geom(f"rack/hole1/wall{i}") for i in range(12)]
        assert all(g.group == HIDDEN_GROUP and g.contype != 0 for g in ring)  # hidden, still colliding
        twin = m.geom("rack/hole1/wall0/boxes")
        assert twin.type == mujoco.mjtGeom.mjGEOM_MESH and twin.contype == twin.conaffinity == 0
        assert twin.group < HIDDEN_GROUP and twin.bodyid == ring[0].bodyid
        # the twin's vertices, placed in the world, span the ring's boxes exactly
        mesh = int(twin.dataid[0])
        va, vn = m.mesh_vertadr[mesh], m.mesh_vertnum[mesh]
        world = d.geom_xpos[twin.id] + m.mesh_vert[va : va + vn] @ d.geom_xmat[twin.id].reshape(3, 3).T
        corners = []
        for g in ring:
            signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])
            corners.append(
                d.geom_xpos[g.id] + (signs * m.geom_size[g.id]) @ d.geom_xmat[g.id].reshape(3, 3).T
            )
        corners = np.concatenate(corners)
        np.testing.assert_allclose(world.min(0), corners.min(0), atol=1e-6)
        np.testing.assert_allclose(world.max(0), corners.max(0), atol=1e-6)
        assert m.geom("tray/floor").group < HIDDEN_GROUP  # a large box is drawn as it is
    finally:
        sim.close()


def test_light_meshes_keep_the_physics_and_almost_the_images() -> None:
    cams = ("top", "left_wrist", "right_wrist")
    light = AlohaSim(SimConfig(cameras=cams, image_size=(96, 96), render_threads=0), seed=3)
    full = AlohaSim(SimConfig(cameras=cams, image_size=(96, 96), render_threads=0, visual_mesh_mm=0), seed=3)
    try:
        m_light, m_full = light.physics.model.ptr, full.physics.model.ptr
        assert drawn_faces(m_full) == 60580 and drawn_faces(m_light) < 0.4 * drawn_faces(m_full)
        twins = [
            m_light.geom(g).name for g in range(m_light.ngeom) if m_light.geom(g).name.endswith("/visual")
        ]
        assert "vx300s_left/7_gripper/visual" in twins
        for name in twins:  # drawn but never touching, the original hidden from the cameras
            g, src = m_light.geom(name), m_light.geom(name.removesuffix("/visual"))
            assert g.contype == 0 and g.conaffinity == 0 and src.group == HIDDEN_GROUP
        np.testing.assert_array_equal(m_light.body_mass, m_full.body_mass)
        # the arms close on the cube's side of the table: contacts, gripper friction, the same bits
        rng = np.random.default_rng(0)
        home = np.asarray(light.description.home, dtype=np.float64)
        for _ in range(40):
            a = home + rng.normal(0, 0.3, 14)
            light.act(a), full.act(a)
            np.testing.assert_array_equal(light.physics.data.qpos, full.physics.data.qpos)
        assert light.physics.data.ncon == full.physics.data.ncon > 0
        a, b = light.observe()["images"], full.observe()["images"]
        for cam in cams:
            diff = np.abs(a[cam].astype(int) - b[cam].astype(int))
            assert diff.mean() < 3.0, (cam, diff.mean())  # grey levels of 255
            assert not np.array_equal(a[cam], b[cam])  # and they are other meshes
    finally:
        light.close(), full.close()


def test_the_grid_is_checked_stored_and_recovered(tmp_path) -> None:
    from tvfdit.eval.evaluate import EvalConfig, recorded_scene
    from tvfdit.sim.record import RecordConfig, record_dataset

    for bad in (lambda: SimConfig(visual_mesh_mm=-1), lambda: EvalConfig(visual_mesh_mm=-1),
                lambda: RecordConfig(task="transfer_cube", episodes=1, out=tmp_path, visual_mesh_mm=-1)):  # fmt: skip
        with pytest.raises(ValueError, match="visual_mesh_mm=-1"):
            bad()
    config = RecordConfig(task="transfer_cube", episodes=1, out=tmp_path / "ds", image_size=32)
    assert config.manifest()["visual_mesh_mm"] == 2.0
    # a staging folder without the setting is not resumed with it: no silent mix
    config.staging.mkdir(parents=True)
    other = {k: v for k, v in config.manifest().items() if k != "visual_mesh_mm"}
    (config.staging / "manifest.json").write_text(json.dumps(other))
    with pytest.raises(ValueError, match=r"visual_mesh_mm.*\(None, 2\.0\)"):
        record_dataset(config, resume=True, progress=False)

    def checkpoint(name: str, meta: dict) -> str:
        (tmp_path / name).mkdir()
        (tmp_path / name / "config.json").write_text(json.dumps(meta))
        return str(tmp_path / name)

    assert recorded_scene(checkpoint("real", {})) == {"fovy": (), "visual_mesh_mm": 2.0}  # not sim data
    unset = {"recorded_with": {"task": "transfer_cube"}}  # a recording that does not say: the default
    assert recorded_scene(checkpoint("unset", unset))["visual_mesh_mm"] == 2.0
    new = {"recorded_with": {"visual_mesh_mm": 3.0, "fovy": [["top", 45]]}}
    assert recorded_scene(checkpoint("new", new)) == {"fovy": (("top", 45.0),), "visual_mesh_mm": 3.0}
