"""The kinds of things a pretraining frame's pixels show, from the scene's geom and body names.

A kind names what a thing is or where a place is ("tube", "rack hole 3", "gripper"), never the role it
plays in one episode (which tube is the target, which hole the prompt asks for): that is for the prompt
and the policy to carry. Class 0 is the background (no geom).
"""

from __future__ import annotations

import re

import numpy as np

KINDS: tuple[str, ...] = (
    "background",
    "table",
    "arm",
    "gripper",
    "cube",
    "peg",
    "socket",
    "tube",
    "rack",
    "rack hole 1",
    "rack hole 2",
    "rack hole 3",
    "rack hole 4",
    "rack hole 5",
    "tray",
    "brush",
    "spoon",
    "bowl",
    "powder",
    "tube holder",
)
# bumped when a kind is added or a geom maps to another: frame sets of another version are not reused
KINDS_VERSION = 1

# the first element of a body's name -> its kind (bodies of the arms and the rack's holes: below)
_BODY_KINDS = {
    "table": "table",
    "box": "cube",
    "peg": "peg",
    "socket": "socket",
    "rack": "rack",
    "tray": "tray",
    "brush": "brush",
    "spoon": "spoon",
    "powder_bowl": "bowl",
    "holder_ring": "tube holder",
    "tube_holder": "tube holder",
}
_HOLE = re.compile(r"rack/hole(\d+)/")


def geom_kind(body: str, geom: str) -> str:
    """The kind of the geom named ``geom`` on the body named ``body``; raises ValueError for a geom no
    rule knows (a new scene object needs a kind here)."""
    root = body.split("/")[0]
    if root.startswith("vx300s_"):
        return "gripper" if "gripper_finger" in geom else "arm"
    hole = _HOLE.match(geom)
    if hole:
        return f"rack hole {int(hole.group(1)) + 1}"
    if root in _BODY_KINDS:
        return _BODY_KINDS[root]
    if re.fullmatch(r"tube\d*", root):
        return "tube"
    if root.startswith("granule_") or geom == "powder_floor":
        return "powder"
    raise ValueError(
        f"geom {geom!r} of body {body!r} has no kind: add a rule to tvfdit.pretrain.kinds.geom_kind "
        "(and bump KINDS_VERSION)"
    )


def geom_kind_table(model) -> np.ndarray:
    """(ngeom,) uint8: the index in :data:`KINDS` of each geom of the ``mujoco.MjModel``."""
    out = np.empty(model.ngeom, dtype=np.uint8)
    for g in range(model.ngeom):
        body = model.body(model.geom_bodyid[g]).name
        out[g] = KINDS.index(geom_kind(body, model.geom(g).name))
    return out
