"""Light visual meshes: the arms drawn with fewer triangles, the physics untouched.

Software OpenGL spends most of a frame transforming and lighting the scene's triangles: the two
ViperX arms have ~60k, a third of them in the gripper (9000) and gripper-bar (7588) meshes of
each arm, which are finer than a 224 px camera can show. :func:`light_visual_model` gives every
mesh geom of more than ``min_faces`` triangles a drawn twin with its vertices merged on a grid of
``cell`` metres (:func:`cluster_vertices`), and moves the original to geom group 3, which cameras
do not draw. The twin collides with nothing (``contype = conaffinity = 0``) and weighs nothing
(the scenes give every body an explicit inertia and count only geom groups 4-5 towards it), so the
physics is the original's to the bit; only the images change, by well under one grey level on
average at 2 mm.

Many small boxes cost more than their triangles: the renderer spends ~0.03 ms per drawn geom and
camera on this software path, so a lab rack of 61 boxes took 6 ms of a 20 ms frame. The boxes of
one body that share their colour, material and group (:data:`MIN_BOXES` or more) are therefore drawn
as one mesh of all their faces (:func:`box_mesh`; exact: the same triangles), and the boxes move to
the hidden group, colliding as before. Boxes with a face larger than :data:`BATCH_MAX_FACE` each
way stay as they are: MuJoCo lights a box through a grid of quads on each face, a mesh only at
its corners, and a tray's floor would shade differently.

Vertex clustering rather than quadric decimation: quadric simplifiers (``fast-simplification``)
stall at ~5400 of the gripper's 9000 faces (its thin shells and holes block edge collapses), while
merging on a 2 mm grid takes them to 840 and every mesh's error is bounded by the cell.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import mujoco

VISUAL_MESH_MM = 2.0  # the default grid of the drawn meshes (millimetres); 0 draws the originals
HIDDEN_GROUP = 3  # cameras draw geom groups 0-2 by default
MIN_FACES = 200  # meshes with fewer triangles are drawn as they are
MIN_BOXES = 4  # a body's boxes of one look are drawn as one mesh from this many on
BATCH_MAX_FACE = 0.04  # (m) boxes with a face larger than this each way are drawn as they are


def check_visual_mesh_mm(value: float, owner: str = "") -> None:
    """A ValueError naming ``owner`` (e.g. ``"SimConfig."``) unless ``value`` is a grid in millimetres
    (>= 0; 0: the scene's own meshes)."""
    if not value >= 0:  # NaN too
        raise ValueError(f"{owner}visual_mesh_mm={value} must be >= 0 (0: the scene's own meshes)")


def cluster_vertices(verts: np.ndarray, faces: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Merge the vertices of a triangle mesh that share a grid cell of ``cell`` (each becomes their
    mean); drop the triangles that collapse to a line or a point, and any triangle repeated.

    ``verts`` (V, 3) float, ``faces`` (F, 3) int -> (V', 3) float64, (F', 3) int32; every vertex moves
    by less than a cell's diagonal, the surviving faces keep their order and orientation.
    """
    if not cell > 0:
        raise ValueError(f"cluster_vertices: cell={cell} must be > 0 (metres)")
    verts = np.asarray(verts, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    _, cluster, counts = np.unique(
        np.floor(verts / cell).astype(np.int64), axis=0, return_inverse=True, return_counts=True
    )
    cluster = cluster.reshape(-1)
    centres = np.zeros((counts.size, 3))
    np.add.at(centres, cluster, verts)
    centres /= counts[:, None]
    tri = cluster[faces]
    tri = tri[(tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2]) & (tri[:, 0] != tri[:, 2])]
    _, first = np.unique(np.sort(tri, axis=1), axis=0, return_index=True)
    tri = tri[np.sort(first)]  # one of each triangle, in the original order
    used, tri = np.unique(tri, return_inverse=True)  # renumber the vertices still used
    return centres[used], tri.reshape(-1, 3).astype(np.int32)


def box_mesh(
    sizes: np.ndarray, positions: np.ndarray, rotations: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """One triangle mesh of N boxes: ``sizes`` (N, 3) half sizes, ``positions`` (N, 3) and
    ``rotations`` (N, 3, 3) their frames -> (24N, 3) float64 vertices, (12N, 3) int32 faces, every
    triangle wound counter-clockwise seen from outside its box. Each face has its own four vertices,
    so that the renderer's vertex normals are the face's (a box drawn flat, as MuJoCo draws one)."""
    sizes, positions = np.asarray(sizes, dtype=np.float64), np.asarray(positions, dtype=np.float64)
    rotations = np.asarray(rotations, dtype=np.float64)
    corners = np.array([[x, y, z] for z in (-1, 1) for y in (-1, 1) for x in (-1, 1)], dtype=np.float64)
    # the six faces as corner quads (bit 0: +x, bit 1: +y, bit 2: +z), counter-clockwise from outside
    quads = np.array([[0, 4, 6, 2], [1, 3, 7, 5], [0, 1, 5, 4], [2, 6, 7, 3], [0, 2, 3, 1], [4, 5, 7, 6]])
    local = corners[quads.ravel()][None] * sizes[:, None, :]  # (N, 24, 3): four vertices per face
    verts = np.einsum("nij,nkj->nki", rotations, local) + positions[:, None, :]
    quad = 4 * np.arange(6)[:, None]
    tris = np.concatenate([quad + np.array([0, 1, 2]), quad + np.array([0, 2, 3])])  # (12, 3)
    faces = tris[None] + 24 * np.arange(len(sizes))[:, None, None]
    return verts.reshape(-1, 3), faces.reshape(-1, 3).astype(np.int32)


def _batch_boxes(original: mujoco.MjModel, spec: mujoco.MjSpec) -> None:
    """Draw the boxes of each body that share colour, material and group as one mesh (module text)."""
    import mujoco

    batches: dict[tuple, list[int]] = {}
    for g in range(original.ngeom):
        if (
            original.geom_type[g] != mujoco.mjtGeom.mjGEOM_BOX
            or original.geom_group[g] >= HIDDEN_GROUP
            or original.geom_rgba[g, 3] == 0
            or not original.geom(g).name
            or np.sort(original.geom_size[g])[1] * 2 > BATCH_MAX_FACE
        ):
            continue
        key = (
            int(original.geom_bodyid[g]),
            int(original.geom_group[g]),
            int(original.geom_matid[g]),
            tuple(np.round(original.geom_rgba[g], 6)),
        )
        batches.setdefault(key, []).append(g)
    for (_body, group, matid, _rgba), geoms in batches.items():
        if len(geoms) < MIN_BOXES:
            continue
        rotations = np.empty((len(geoms), 9))
        for i, g in enumerate(geoms):
            mujoco.mju_quat2Mat(rotations[i], original.geom_quat[g])
        verts, faces = box_mesh(
            original.geom_size[geoms], original.geom_pos[geoms], rotations.reshape(-1, 3, 3)
        )
        first = original.geom(geoms[0]).name
        mesh = spec.add_mesh()
        mesh.name = f"{first}/boxes"
        mesh.uservert = verts.astype(np.float32).ravel().tolist()
        mesh.userface = faces.ravel().tolist()
        # the vertices are in the body's frame: the twin sits at the body's origin (MuJoCo re-centres
        # the mesh and moves the geom's frame to match)
        parent = spec.geom(first).parent
        drawn = parent.add_geom()
        drawn.name = f"{first}/boxes"
        drawn.type = mujoco.mjtGeom.mjGEOM_MESH
        drawn.meshname = mesh.name
        drawn.pos, drawn.quat = np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0])
        drawn.contype = drawn.conaffinity = 0
        drawn.density = 0.0
        drawn.group = group
        drawn.rgba = original.geom_rgba[geoms[0]].copy()
        if matid >= 0:
            drawn.material = original.mat(matid).name
        for g in geoms:
            spec.geom(original.geom(g).name).group = HIDDEN_GROUP


@dataclass(frozen=True)
class SceneXML:
    """A scene given as MJCF text rather than a file (the lab tasks compose theirs); its includes
    and mesh directory must be absolute paths."""

    text: str
    name: str = "scene"


def light_visual_model(
    xml_path: str | Path | SceneXML, visual_mesh_mm: float = VISUAL_MESH_MM
) -> mujoco.MjModel:
    """The model of ``xml_path`` (a file, or :class:`SceneXML` text) with light drawn twins of its
    fine meshes and its boxes batched into meshes (see the module text); ``visual_mesh_mm = 0``
    compiles the scene as it is."""
    import mujoco

    check_visual_mesh_mm(visual_mesh_mm)
    if isinstance(xml_path, SceneXML):
        original = mujoco.MjModel.from_xml_string(xml_path.text)
    else:
        original = mujoco.MjModel.from_xml_path(str(xml_path))
    if visual_mesh_mm == 0:
        return original
    if isinstance(xml_path, SceneXML):
        spec = mujoco.MjSpec.from_string(xml_path.text)
    else:
        spec = mujoco.MjSpec.from_file(str(xml_path))
    cell = visual_mesh_mm / 1000.0
    twins: dict[int, str] = {}  # mesh id -> its light twin's name (a mesh may serve several geoms)
    for g in range(original.ngeom):
        mesh = int(original.geom_dataid[g])
        if original.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH or original.mesh_facenum[mesh] <= MIN_FACES:
            continue
        if mesh not in twins:
            va, vn = original.mesh_vertadr[mesh], original.mesh_vertnum[mesh]
            fa, fn = original.mesh_faceadr[mesh], original.mesh_facenum[mesh]
            verts, faces = cluster_vertices(
                original.mesh_vert[va : va + vn], original.mesh_face[fa : fa + fn], cell
            )
            twin = spec.add_mesh()
            twin.name = f"{original.mesh(mesh).name}/visual"
            twin.uservert = verts.astype(np.float32).ravel().tolist()
            twin.userface = faces.ravel().tolist()
            twins[mesh] = twin.name
        source = spec.geom(original.geom(g).name)
        if source is None:
            raise ValueError(f"{xml_path}: mesh geom {g} has no name; light visual meshes need named geoms")
        # The compiled mesh is centred on its own frame and the compiled geom pose places that frame
        # in the body: the twin takes both, so it lies where the original lies (MuJoCo re-centres the
        # twin's vertices and moves its frame to match).
        drawn = source.parent.add_geom()
        drawn.name = f"{source.name}/visual"
        drawn.type = mujoco.mjtGeom.mjGEOM_MESH
        drawn.meshname = twins[mesh]
        drawn.pos, drawn.quat = original.geom_pos[g].copy(), original.geom_quat[g].copy()
        drawn.contype = drawn.conaffinity = 0
        drawn.density = 0.0
        drawn.group = int(original.geom_group[g])
        drawn.rgba = original.geom_rgba[g].copy()
        if original.geom_matid[g] >= 0:
            drawn.material = original.mat(int(original.geom_matid[g])).name
        source.group = HIDDEN_GROUP
    _batch_boxes(original, spec)
    return spec.compile()


def drawn_faces(model: mujoco.MjModel) -> int:
    """Triangles of the mesh geoms a camera draws (geom groups 0-2)."""
    import mujoco

    return sum(
        int(model.mesh_facenum[model.geom_dataid[g]])
        for g in range(model.ngeom)
        if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH and model.geom_group[g] < HIDDEN_GROUP
    )
