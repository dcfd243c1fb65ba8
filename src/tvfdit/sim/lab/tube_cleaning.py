"""Task 1 of the paper, test-tube cleaning: the left hand takes a test tube out of a rack, the right
hand pushes a brush into its narrow bore, scrubs with in-out strokes along the tube's axis,
withdraws, and the tube goes back into the rack.

Objects (metres; world frame as in :mod:`tvfdit.sim.waypoints`):

- ``tube`` (free joint ``tube_joint``): an open test tube 12 cm long, bore radius 7 mm, wall
  2.5 mm (19 mm outer diameter; :func:`~tvfdit.sim.lab.base.tube_geoms`), its body frame at its
  centre with z out through the mouth; 20 g.
- ``brush`` (``brush_joint``): a handle (a 10 x 2 x 2 cm box with a rubber grip) and a head (a
  capsule of radius 5 mm, 10 cm long: 2 mm of radial clearance in the bore; soft contacts, the
  bristles give a few millimetres) along the body's -x axis; its frame at the handle's centre, the
  head's rounded tip 15 cm from it; 40 g, its centre of mass 1 cm towards the head.
- ``rack`` (``rack_joint``): a heavy (1 kg) block, 5.6 cm square and 4.5 cm high, with a square
  hole of half-width 13 mm (3.5 mm clearance around the tube) chamfered 4 mm at its top, and a
  floor the tube stands on.

The seed places the rack (with the tube standing in it) left of the middle and the brush, head to
the left, right of it, each with a random yaw.

Expert: the left hand closes on the tube from the side, 4 cm below the mouth (fingers along +x
pitched 25 degrees down), lifts it out and pitches it 90 degrees more, so that its mouth faces the
right hand along +x, at (-0.02, 0.5, 0.2); the right hand picks the brush up at its centre of mass
(fingers pitched 60 degrees down, as the insertion peg). At the first check it turns the brush onto
the tube's axis as the joint scene shows it and lines the tip up 12 mm out of the mouth; at the
second, with the hand still there, it re-aims; it pushes in slowly and scrubs (3 strokes between
2.5 and 8 cm deep, half a second each way), then pulls out and backs off. The left hand turns the
tube upright over the rack; at the third check it re-aims the tube over the hole as seen, lowers it
in, opens and backs off along its fingers.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from tvfdit.sim import scenes
from tvfdit.sim.lab.base import (
    FINGERS,
    IRRELEVANT_PROMPT,
    GeomSets,
    LabTask,
    Progress,
    _f,
    body_pose,
    tube_geoms,
)
from tvfdit.sim.waypoints import (
    Pose,
    Waypoint,
    pitched,
    quat_axis_angle,
    quat_mul,
    rotate,
    rotation_between,
    turn_about_z,
)
from tvfdit.sim.waypoints import v as _v
from tvfdit.sim.waypoints import wp as _wp

# the tube
BORE = 0.007  # bore radius
WALL = 0.0025
TUBE_LEN = 0.12
TUBE_R = BORE + WALL  # outer radius
# the brush: handle box half sizes, head radius and length, the tip's distance from the frame
HANDLE = (0.05, 0.01, 0.01)
HEAD_R, HEAD_LEN = 0.005, 0.10
TIP = HANDLE[0] + HEAD_LEN
BRUSH_COM = -0.01  # its centre of mass on the handle, 1 cm from the handle's centre towards the head
# the rack: hole half-width, floor thickness, height (at the chamfer's rim), outer half-width
HOLE = TUBE_R + 0.0035
CHAMFER = 0.004  # the hole's funnel: this much wider at the top, 45 degrees
FLOOR, RACK_H = 0.005, 0.045
RACK_HALF = HOLE + 0.015
TUBE_IN_RACK_Z = FLOOR + TUBE_LEN / 2  # the tube's centre, standing in the rack
GRASP_ON_TUBE = 0.02  # the left hand's grasp point: this far from the tube's centre towards the mouth

# stages: insertion depth of the head's tip below the mouth (on the axis, inside the bore)
INSERTED = 0.02
SHALLOW, DEEP = 0.04, 0.065  # a stroke: deeper than DEEP, then back above SHALLOW
STROKES = 3

_GEOM = 'condim="4" solimp="0.95 0.99 0.001" solref="0.005 1" friction="1 0.005 0.0001"'
# the tube's walls and the brush's handle: more torsional friction, so that a pinch holds its angle
_HELD_GEOM = 'condim="4" solimp="0.95 0.99 0.001" solref="0.005 1" friction="1 0.05 0.0001"'
# the brush's head: soft bristles that give a few millimetres and slide along the bore (its
# contact parameters win over the tube's: priority)
_HEAD_GEOM = 'condim="3" priority="1" solimp="0.3 0.9 0.003" solref="0.02 1" friction="0.3 0.005 0.0001"'
# the handle: a rubber grip
_HANDLE_GEOM = 'condim="4" solimp="0.95 0.99 0.001" solref="0.005 1" friction="2 0.05 0.0001"'


def _objects_xml() -> str:
    tube = tube_geoms("tube", BORE, WALL, TUBE_LEN, segments=12, rgba="0.8 0.9 1 0.55", attrs=_HELD_GEOM)
    hx, hy, hz = HANDLE
    walls = _rack_geoms()
    return f"""
        <body name="rack" pos="-0.15 0.5 0">
            <joint name="rack_joint" type="free" frictionloss="0.01"/>
            <inertial pos="0 0 {RACK_H / 2:.6g}" mass="1" diaginertia="0.0005 0.0005 0.0005"/>
            {walls}
        </body>
        <body name="tube" pos="-0.15 0.5 {TUBE_IN_RACK_Z:.6g}">
            <joint name="tube_joint" type="free" frictionloss="0.001"/>
            <inertial pos="0 0 0" mass="0.02" diaginertia="5e-5 5e-5 1e-5"/>
            {tube}
        </body>
        <body name="brush" pos="0.15 0.5 {hz:.6g}">
            <joint name="brush_joint" type="free" frictionloss="0.001"/>
            <inertial pos="{BRUSH_COM:.6g} 0 0" mass="0.04" diaginertia="2e-5 1.5e-4 1.5e-4"/>
            <geom name="brush/handle" type="box" size="{hx:.6g} {hy:.6g} {hz:.6g}" rgba="0.9 0.5 0.1 1" {_HANDLE_GEOM}/>
            <geom name="brush/head" type="capsule" size="{HEAD_R:.6g} {HEAD_LEN / 2 - HEAD_R:.6g}"
                  pos="{-hx - HEAD_LEN / 2:.6g} 0 0" quat="0.707107 0 0.707107 0" rgba="0.7 0.7 0.7 1" {_HEAD_GEOM}/>
            <geom name="brush/bristles/visual" type="cylinder" size="{HEAD_R + 0.0003:.6g} 0.02"
                  pos="{-TIP + 0.02:.6g} 0 0" quat="0.707107 0 0.707107 0" rgba="1 1 1 1"
                  contype="0" conaffinity="0" group="1"/>
        </body>
"""


def _rack_geoms() -> str:
    """The rack's geoms: a floor, four walls on it around the hole and, along the hole's top edges, four
    boxes turned 45 degrees whose faces make a chamfer :data:`CHAMFER` wide (a funnel into the hole)."""
    w = (RACK_HALF - HOLE) / 2  # half thickness of a wall
    h = (RACK_H - CHAMFER - FLOOR) / 2  # half height of a wall, standing on the floor
    rgba = 'rgba="0.3 0.5 0.8 1"'
    # the floor spans the whole footprint and alone touches the table (4 contacts, not 20)
    out = [
        f'<geom name="rack/floor" type="box" size="{_f((RACK_HALF, RACK_HALF, FLOOR / 2))}" '
        f'pos="0 0 {FLOOR / 2:.6g}" {rgba} {_GEOM}/>'
    ]
    for i, (x, y, sx, sy) in enumerate(
        (
            (HOLE + w, 0, w, RACK_HALF),
            (-HOLE - w, 0, w, RACK_HALF),
            (0, HOLE + w, HOLE, w),
            (0, -HOLE - w, HOLE, w),
        )
    ):
        out.append(
            f'<geom name="rack/wall{i}" type="box" size="{_f((sx, sy, h))}" pos="{_f((x, y, FLOOR + h))}" '
            f"{rgba} {_GEOM}/>"
        )
    d = CHAMFER / np.sqrt(2)  # the half diagonal of the chamfer's square section
    for i in range(4):
        yaw = turn_about_z(90 * i)
        pos = rotate(yaw, _v(HOLE + CHAMFER, 0, RACK_H - CHAMFER))
        quat = quat_mul(yaw, quat_axis_angle((0, 1, 0), 45))
        out.append(
            f'<geom name="rack/chamfer{i}" type="box" size="{_f((d, HOLE + CHAMFER, d))}" pos="{_f(pos)}" '
            f'quat="{_f(quat)}" {rgba} {_GEOM}/>'
        )
    return "\n            ".join(out)


def _zaxis(quat: np.ndarray) -> np.ndarray:
    return rotate(quat, np.array([0.0, 0.0, 1.0]))


def _xaxis(quat: np.ndarray) -> np.ndarray:
    return rotate(quat, np.array([1.0, 0.0, 0.0]))


# ------------------------------------------------------------------------------ stages


class CleaningProgress(Progress):
    """Stages: 1 the left fingers hold the tube off the rack; 2 the right fingers hold the brush off
    the table; 3 the head's tip is >= :data:`INSERTED` deep in the bore; 4 :data:`STROKES` strokes
    (deeper than :data:`DEEP`, back above :data:`SHALLOW`); 5 the brush is out and the tube stands
    upright in the rack's hole, let go."""

    def __init__(self, task: LabTask, physics: Any) -> None:
        super().__init__(task, physics)
        model = physics.model
        self.geoms = GeomSets(
            model,
            {
                "tube": GeomSets.prefixed(model, "tube/"),
                "brush": GeomSets.prefixed(model, "brush/"),
                "rack": GeomSets.prefixed(model, "rack/"),
                "table": ["table"],
                "left": FINGERS["left"],
                "right": FINGERS["right"],
            },
        )
        self.tube_z0 = body_pose(physics, "tube")[0][2]
        self.brush_z0 = body_pose(physics, "brush")[0][2]
        self.strokes = 0
        self.deep = False
        self.max_depth = -np.inf
        self.rim_hit = False
        self.dropped: str | None = None

    def _depth(self, physics: Any) -> tuple[float, bool]:
        """The head tip's depth below the tube's mouth along its axis, and whether it is in the bore."""
        tube, rt = body_pose(physics, "tube")
        brush, rb = body_pose(physics, "brush")
        axis = rt[:, 2]
        mouth = tube + axis * (TUBE_LEN / 2)
        tip = brush - rb[:, 0] * TIP
        rel = mouth - tip
        depth = float(rel @ axis)
        radial = float(np.linalg.norm(rel - depth * axis))
        return depth, radial < BORE

    def _holds(self, pairs: set, hand: str, obj: str) -> bool:
        ids = self.geoms.ids
        return all(any((f, g) in pairs for g in ids[obj]) for f in ids[hand])

    def reached(self, stage: int, physics: Any) -> bool:
        pairs = self.geoms.pairs(physics)
        if stage == 1:
            lifted = body_pose(physics, "tube")[0][2] > self.tube_z0 + 0.02
            return lifted and self._holds(pairs, "left", "tube")
        if stage == 2:
            lifted = body_pose(physics, "brush")[0][2] > self.brush_z0 + 0.02
            return lifted and self._holds(pairs, "right", "brush")
        if stage == 3:
            depth, inside = self._depth(physics)
            return inside and depth >= INSERTED
        if stage == 4:
            return self.strokes >= STROKES
        return self._back_in_rack(physics, pairs)

    def _back_in_rack(self, physics: Any, pairs: set) -> bool:
        depth, inside = self._depth(physics)
        if inside and depth > 0:
            return False
        tube, rt = body_pose(physics, "tube")
        rack, rr = body_pose(physics, "rack")
        bottom = tube - rt[:, 2] * (TUBE_LEN / 2)
        local = rr.T @ (bottom - rack)
        upright = rt[2, 2] > np.cos(np.deg2rad(15))
        in_hole = abs(local[0]) < HOLE and abs(local[1]) < HOLE and local[2] < RACK_H
        return upright and in_hole and not self.geoms.touching(pairs, "left", "tube")

    def observe(self, physics: Any) -> None:
        depth, inside = self._depth(physics)
        if inside:
            self.max_depth = max(self.max_depth, depth)
            if not self.deep and depth > DEEP:
                self.deep = True
            elif self.deep and depth < SHALLOW:
                self.deep = False
                self.strokes += 1
        elif self.deep and depth < SHALLOW:  # pulled out from deep (off the axis)
            self.deep = False
            self.strokes += 1
        if self.stage < self.task.spec.max_reward and self.dropped is None:
            pairs = self.geoms.pairs(physics)
            if self.stage >= 1 and self.geoms.touching(pairs, "tube", "table"):
                self.dropped = "tube dropped"
            elif self.stage >= 2 and self.geoms.touching(pairs, "brush", "table"):
                self.dropped = "brush dropped"
            if self.stage == 2 and self.geoms.touching(pairs, "brush", "tube") and depth < INSERTED:
                self.rim_hit = True

    def metrics(self) -> dict[str, float]:
        return {"strokes": float(self.strokes), "max_depth_cm": 100 * max(self.max_depth, 0.0)}

    def failure(self) -> str | None:
        if self.dropped is not None:
            return self.dropped
        if self.stage == 2:
            return "brush hit the tube's rim" if self.rim_hit else "brush never inserted"
        if self.stage == 3:
            return f"only {self.strokes} of {STROKES} strokes"
        return None


# ------------------------------------------------------------------------------ the task

# the left hand holds the upright tube with its fingers along +x pitched 25 degrees down (jaws
# closing along y; level fingers so low near the arm's base ask for its wrist's limit); pitched 90
# degrees more, the tube's mouth faces +x
GRIP_PITCH = 25
_UPRIGHT = pitched("left", GRIP_PITCH)
_TILTED = pitched("left", GRIP_PITCH + 90)
_FINGERS_L = rotate(_UPRIGHT, _v(1, 0, 0))  # where the fingers point
_DOWN_R = pitched("right", 60)
# the left hand holds the tube's grasp point here, mouth to +x; the brush's tip lines up this far
# out of the mouth, then scrubs between these depths
HOLD_L = np.array([-0.06, 0.5, 0.2])
LINE_UP = 0.012
STROKE_DEPTHS = (0.025, 0.08)
OVER_HOLE = 0.03  # the tube's bottom this far above the rack's top before it goes in
BRUSH_GRASP_Z = 0.02  # the right hand's grasp point over the handle's centre (as the insertion peg)
CHECKS = (270, 320, 620)


PROMPTS = {  # the paper's, verbatim
    "irrelevant": IRRELEVANT_PROMPT,
    "concise": "brush the tube.",
    "detailed": "take the tube with left hand and scrub with the brush in your right hand.",
}


class TubeCleaning(LabTask):
    spec = scenes.TaskSpec(
        "tube_cleaning",
        ("tube_joint", "brush_joint", "rack_joint"),
        760,
        (
            "tube grasped",
            "brush grasped",
            "brush inserted",
            f"{STROKES} strokes done",
            "tube back in the rack",
        ),
        CHECKS,
        lab=True,
    )
    objects_xml = _objects_xml()
    prompts = PROMPTS

    def sample_poses(self, seed: int) -> dict[str, np.ndarray]:
        rng = np.random.default_rng([seed, 0x74756265])
        rx, ry = rng.uniform(-0.13, -0.06), rng.uniform(0.45, 0.6)
        ryaw = rng.uniform(-45, 45)
        bx, by = rng.uniform(0.12, 0.2), rng.uniform(0.42, 0.6)
        byaw = rng.uniform(-15, 15)
        # the brush's tip clear of the rack (its corners reach out sqrt(2) half-widths) by 1 cm
        bx = max(bx, rx + np.sqrt(2) * RACK_HALF + 0.01 + TIP * np.cos(np.deg2rad(byaw)))
        return {
            "rack_joint": np.r_[rx, ry, 0.0, turn_about_z(ryaw)],
            "tube_joint": np.r_[rx, ry, TUBE_IN_RACK_Z, 1.0, 0, 0, 0],
            "brush_joint": np.r_[bx, by, HANDLE[2], turn_about_z(byaw)],
        }

    def progress(self, physics: Any) -> Progress:
        return CleaningProgress(self, physics)

    def plan(
        self,
        poses: dict[str, np.ndarray],
        start: dict[str, Pose],
        looks: dict[int, dict[str, np.ndarray]],
        approach: dict[str, np.ndarray],
    ) -> dict[str, list[Waypoint]]:
        return {
            "left": self._plan_left(poses, start["left"], looks, approach["left"]),
            "right": self._plan_right(poses, start["right"], looks, approach["right"]),
        }

    @staticmethod
    def _plan_left(poses, start, looks, approach) -> list[Waypoint]:
        l0, lq0 = start
        tube = poses["tube_joint"][:3]
        grasp = tube + _v(0, 0, GRASP_ON_TUBE)
        lifted = grasp + _v(0, 0, 0.12)
        rack = poses["rack_joint"][:3]
        over = np.array([rack[0], rack[1], RACK_H + OVER_HOLE + TUBE_LEN / 2 + GRASP_ON_TUBE])
        quat_in = _UPRIGHT
        into = over - _v(0, 0, OVER_HOLE + RACK_H - FLOOR - 0.004)
        aligned = over
        seen = looks.get(CHECKS[2])
        if seen is not None:  # turn the seen tube upright about the grasp point, over the seen hole
            axis = _zaxis(seen["tube_joint"][3:])
            turn = rotation_between(axis, np.array([0.0, 0, 1]))
            held = rotate(turn, seen["tube_joint"][:3] - seen["left"][:3])
            rack = seen["rack_joint"][:3]
            lag = over - seen["left"][:3]
            centre = np.array([rack[0], rack[1], RACK_H + OVER_HOLE * 0.5 + TUBE_LEN / 2])
            aligned = centre - held + lag
            into = aligned - _v(0, 0, OVER_HOLE * 0.5 + RACK_H - FLOOR - 0.003)
            quat_in = quat_mul(turn, _UPRIGHT)
        back = into - 0.07 * _FINGERS_L
        c2 = CHECKS[2]
        return [
            _wp(0, l0, lq0, 0.0),
            _wp(80, grasp + _v(-0.07, 0, 0.07) + approach, _UPRIGHT, 1.0),  # behind and above it, open
            _wp(115, grasp - 0.06 * _FINGERS_L, _UPRIGHT, 1.0),  # behind it
            _wp(145, grasp, _UPRIGHT, 1.0),  # fingers around it
            _wp(165, grasp, _UPRIGHT, 0.0),  # grasp
            _wp(200, lifted, _UPRIGHT, 0.0),  # out of the rack
            _wp(250, HOLD_L, _TILTED, 0.0),  # mouth to the right hand
            _wp(550, HOLD_L, _TILTED, 0.0),  # while the brush scrubs
            _wp(c2 - 10, over, _UPRIGHT, 0.0),  # upright over the hole
            _wp(c2, over, _UPRIGHT, 0.0),
            _wp(c2 + 30, aligned, quat_in, 0.0),
            _wp(c2 + 70, into, quat_in, 0.0),  # in
            _wp(c2 + 90, into, quat_in, 1.0),  # let go
            _wp(c2 + 120, back, quat_in, 1.0),
            _wp(max(c2 + 121, TubeCleaning.spec.episode_len), back, quat_in, 1.0),
        ]

    @staticmethod
    def _plan_right(poses, start, looks, approach) -> list[Waypoint]:
        r0, rq0 = start
        brush = poses["brush_joint"]
        yaw_q = brush[3:]
        down = quat_mul(yaw_q, _DOWN_R)  # jaws across the handle
        com = brush[:3] + rotate(yaw_q, _v(BRUSH_COM, 0, 0))
        grasp = np.array([com[0], com[1], BRUSH_GRASP_Z])  # at its centre of mass
        # planned: the tube level at HOLD_L, the brush along -x from the grasp point
        tube_c, axis = HOLD_L - _v(GRASP_ON_TUBE, 0, 0), _v(1, 0, 0)  # axis: out through the mouth
        held = _v(-BRUSH_COM, 0, HANDLE[2] - BRUSH_GRASP_Z)
        mouth = tube_c + axis * (TUBE_LEN / 2)
        hold = mouth + axis * (TIP + LINE_UP + 0.04) - held  # the tip 4 cm short of the line-up
        at, q = _aimed(mouth, axis, held, _DOWN_R)
        aim, enter, _ = CHECKS
        if aim in looks:  # turn the brush onto the seen tube's axis
            at, q = _aim(looks[aim], hold, q)
        line_up = at(-LINE_UP)
        if enter in looks:  # again, still, with the tip at the mouth
            at, q = _aim(looks[enter], line_up, q)
        shallow, deep = STROKE_DEPTHS
        out = [
            _wp(0, r0, rq0, 0.0),
            _wp(90, grasp + _v(0, 0, 0.1) + approach, down, 1.0),  # above the handle, open
            _wp(130, grasp, down, 1.0),
            _wp(160, grasp, down, 0.0),  # grasp
            _wp(190, grasp + _v(0, 0, 0.08), down, 0.0),  # lift
            _wp(240, hold, _DOWN_R, 0.0),  # face the tube's mouth
            _wp(aim, hold, _DOWN_R, 0.0),
            _wp(enter - 10, line_up, q, 0.0),  # on the axis, the tip just out of the mouth
            _wp(enter, line_up, q, 0.0),
            _wp(enter + 60, at(shallow), q, 0.0),  # in, slowly
        ]
        t = enter + 60
        for _ in range(STROKES):  # scrub
            out += [_wp(t + 25, at(deep), q, 0.0), _wp(t + 50, at(shallow), q, 0.0)]
            t += 50
        away = at(-0.03) + _v(0.08, 0, 0.05)
        out += [
            _wp(t + 25, at(-0.03), q, 0.0),  # out
            _wp(t + 55, away, q, 0.0),  # back off
            _wp(max(t + 56, TubeCleaning.spec.episode_len), away, q, 0.0),
        ]
        return out


def _aimed(mouth: np.ndarray, axis: np.ndarray, held: np.ndarray, quat: np.ndarray):
    """(depth -> the right hand's grasp point with the brush's tip that deep in the mouth, the
    hand's orientation), for a brush ``held`` (its frame from the grasp point) along -``axis``."""

    def at(depth: float) -> np.ndarray:
        return mouth + axis * (TIP - depth) - held

    return at, quat


def _aim(seen: dict[str, np.ndarray], planned: np.ndarray, quat: np.ndarray):
    """:func:`_aimed` from a look: the brush turned (about the grasp point) onto the seen tube's
    axis, and led by the hand's tracking error (``planned`` minus the seen grasp point)."""
    tube_c, axis = seen["tube_joint"][:3], _zaxis(seen["tube_joint"][3:])
    turn = rotation_between(-_xaxis(seen["brush_joint"][3:]), -axis)
    held = rotate(turn, seen["brush_joint"][:3] - seen["right"][:3])
    at, q = _aimed(
        tube_c + axis * (TUBE_LEN / 2), axis, held - (planned - seen["right"][:3]), quat_mul(turn, quat)
    )
    return at, q


TASK = TubeCleaning()
