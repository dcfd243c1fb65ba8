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
    fine meshes (see the module text); ``visual_mesh_mm = 0`` compiles the scene as it is."""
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
    return spec.compile()


def drawn_faces(model: mujoco.MjModel) -> int:
    """Triangles of the mesh geoms a camera draws (geom groups 0-2)."""
    import mujoco

    return sum(
        int(model.mesh_facenum[model.geom_dataid[g]])
        for g in range(model.ngeom)
        if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH and model.geom_group[g] < HIDDEN_GROUP
    )
