"""The paper's Task 2, test-tube arrangement: pick the target tube out of a tray among others, hand it
over, and stand it upright in a designated hole of a rack.

Scene (world frame: x to the right arm, y away from the robots' bases, z up; metres):

- a tray (a 3 mm floor, walls 4 mm thick and 25 mm high) on the right half of the table, its
  inside x in [0.02, 0.25], y in [0.38, 0.66];
- :data:`N_TUBES` test tubes (16 mm across, 15 cm long, a capsule: round bottom, 12 g) lying in the
  tray on their side, each pose drawn from the seed: centre anywhere in the tray, cap pointing
  towards the left arm within +-45 degrees, at least 1 cm between tubes and the target's grasp
  (where the right hand's open fingers come down) clear of the others and of the walls. Tube 0 is
  the target: its cap is red, the others' are blue;
- a rack (fixed) on the left half: a 1 cm base plate with :data:`N_HOLES` sockets in a row along x
  (inner radius 11 mm, 3 mm around the tube; their tops 5.5 cm above the table). Holes are counted
  from the robot's left (the left arm's side, -x): the first hole is the leftmost.

``tube_arrangement`` always asks for the middle (third) hole; ``tube_arrangement_hole`` draws the
hole from the seed (:meth:`TubeArrangementTask.target_hole`) and names it in the prompts
(:meth:`TubeArrangementTask.prompt_variants`); both tasks lay out the same tubes for a seed. The
designated hole is also written into the scene as the start position of an invisible body (no
geoms, gravity compensated: it never moves or touches anything), so the episode's reward stages
know it from the physics alone.

Stages (latched, in order):

1. target grasped: a right finger touches the target, which touches neither the tray nor the
   table and is 2 cm above where it lay;
2. handed over: a left finger touches it, no right finger does, and it is off the tray and table;
3. above the hole: its bottom within 1 cm of the designated hole's axis, less than 5 cm above the
   socket's top, the tube within 15 degrees of upright;
4. inserted upright (success): its bottom below the socket's top, inside the designated hole, tilt
   under 10 degrees, and no other tube moved more than 2 cm from where it lay so far.

A knock (another tube's centre more than 2 cm from its start) is the recorded failure cause
(:meth:`TubeArrangementProgress.failure`: "knocked another tube (moved 3.1 cm)"): it keeps an
episode that inserts the tube afterwards from succeeding. :meth:`TubeArrangementProgress.metrics`
reports the largest displacement of another tube and how many were knocked. A tube put into
another hole than the designated one is a failure cause too ("put the tube in the second hole, not
the third").

A tube lying on the tray can only be pinched by the fingertips (they reach the floor 8 mm below the
tube's axis), where MuJoCo's soft contacts let a held object creep out; the tubes' contacts
therefore take their own, harder impedance (``priority``, :data:`TUBE_ATTRS`).

Expert plan (:data:`EPISODE_LEN` steps; checks at :data:`CHECKS`): the right hand, fingers straight
down and turned about z so its jaws close across the target, comes down on the target's lower part
(4 cm from its bottom), grasps it, lifts it 8 cm, and carries it to the hand-over point while
turning it upright (cap up, fingers level towards the left arm). The left hand, fingers pitched 60
degrees down, waits up and left of the tube's top; at the first check it closes on the tube's upper
end (3 cm below the top) where the tube really is, the right hand lets go and backs off. At the second check the left hand
re-aims so that the tube's bottom is on the hole's axis and the tube is upright (correcting how it
sits in the hand), carries it above the hole, re-aims once more at the third check, lowers it in,
lets go and backs off.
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
    v,
    wp,
)

N_TUBES = 4
N_HOLES = 5
ORDINALS = ("first", "second", "third", "fourth", "fifth")
FIXED_HOLE = 2  # tube_arrangement: the middle hole

# the tubes: a capsule along the body's z axis (round bottom at -z, cap at +z), centred on the body
TUBE_RADIUS = 0.008
TUBE_LENGTH = 0.15
TUBE_MASS = 0.012
HALF = TUBE_LENGTH / 2
CAP_LENGTH = 0.016

# the tray: inside x0..x1, y0..y1; floor top at TRAY_FLOOR
TRAY_X = (0.02, 0.25)
TRAY_Y = (0.38, 0.66)
TRAY_FLOOR = 0.003
TRAY_WALL = 0.004
TRAY_WALL_TOP = 0.028

# the rack: sockets in a row along x (first = leftmost), their bottom on a plate, top at RACK_TOP
HOLE_SPACING = 0.035
RACK_CENTRE = np.array([-0.15, 0.55])
HOLES = np.array(
    [[RACK_CENTRE[0] + (i - (N_HOLES - 1) / 2) * HOLE_SPACING, RACK_CENTRE[1]] for i in range(N_HOLES)]
)
HOLE_RADIUS = 0.011
HOLE_WALL = 0.003
RACK_PLATE = 0.01  # the plate's top: where an inserted tube's bottom rests
RACK_TOP = 0.055

# the sampler: cap direction within this of -x; gaps between tubes; the target's grasp clearance
YAW_SPREAD = np.deg2rad(45)
MIN_GAP = 0.01
GRASP_FROM_BOTTOM = 0.04  # where along the target the right hand closes
CLEAR_ALONG = 0.045  # half length (along the target) and half width (across) of the box the open
CLEAR_ACROSS = 0.05  # right fingers sweep, plus a margin, kept free of other tubes' axes
MARKER_Z = -0.3  # the invisible hole marker's height (below the table: nothing there)

KNOCK = 0.02  # another tube moved more than this: knocked

TUBE_ATTRS = 'condim="4" priority="1" friction="1 0.02 0.0001" solref="0.004 1" solimp="0.99 0.9999 0.001"'


def _objects_xml() -> str:
    cx, cy = (TRAY_X[0] + TRAY_X[1]) / 2, (TRAY_Y[0] + TRAY_Y[1]) / 2
    hx, hy = (TRAY_X[1] - TRAY_X[0]) / 2, (TRAY_Y[1] - TRAY_Y[0]) / 2
    wall_h = (TRAY_WALL_TOP - TRAY_FLOOR) / 2
    wz = TRAY_FLOOR + wall_h
    t = TRAY_WALL / 2
    tray_rgba = 'rgba="0.35 0.38 0.45 1"'
    tray = [
        f'<geom name="tray/floor" type="box" size="{_f((hx + TRAY_WALL, hy + TRAY_WALL, TRAY_FLOOR / 2))}" '
        f'pos="0 0 {TRAY_FLOOR / 2:.6g}" {tray_rgba}/>',
        f'<geom name="tray/wall_left" type="box" size="{_f((t, hy + TRAY_WALL, wall_h))}" '
        f'pos="{_f((-hx - t, 0, wz))}" {tray_rgba}/>',
        f'<geom name="tray/wall_right" type="box" size="{_f((t, hy + TRAY_WALL, wall_h))}" '
        f'pos="{_f((hx + t, 0, wz))}" {tray_rgba}/>',
        f'<geom name="tray/wall_front" type="box" size="{_f((hx, t, wall_h))}" pos="{_f((0, -hy - t, wz))}" {tray_rgba}/>',
        f'<geom name="tray/wall_back" type="box" size="{_f((hx, t, wall_h))}" pos="{_f((0, hy + t, wz))}" {tray_rgba}/>',
    ]
    rack_rgba = "0.3 0.55 0.35 1"
    rack_len = N_HOLES * HOLE_SPACING + 0.01
    socket_h = RACK_TOP - RACK_PLATE
    rack = [
        f'<geom name="rack/plate" type="box" size="{_f((rack_len / 2, 0.025, RACK_PLATE / 2))}" '
        f'pos="0 0 {RACK_PLATE / 2:.6g}" rgba="{rack_rgba}"/>'
    ]
    for i, (x, _) in enumerate(HOLES):
        ring = tube_geoms(
            f"rack/hole{i}", HOLE_RADIUS, HOLE_WALL, socket_h, segments=12, rgba=rack_rgba, bottom=False
        )
        rack.append(
            f'<body name="rack/hole{i}" pos="{_f((x - RACK_CENTRE[0], 0, RACK_PLATE + socket_h / 2))}">'
        )
        rack.append(ring)
        rack.append("</body>")
    tubes = []
    inertia = (
        TUBE_MASS * (3 * TUBE_RADIUS**2 + TUBE_LENGTH**2) / 12,
        TUBE_MASS * (3 * TUBE_RADIUS**2 + TUBE_LENGTH**2) / 12,
        TUBE_MASS * TUBE_RADIUS**2 / 2,
    )
    for i in range(N_TUBES):
        cap = "0.9 0.1 0.1 1" if i == 0 else "0.15 0.3 0.9 1"
        tubes.append(
            f'<body name="tube{i}" pos="{_f((0.1, 0.4 + 0.05 * i, 0.2))}">\n'
            f'  <joint name="tube{i}_joint" type="free" damping="0.0005"/>\n'
            f'  <inertial pos="0 0 0" mass="{TUBE_MASS}" diaginertia="{_f(inertia)}"/>\n'
            f'  <geom name="tube{i}" type="capsule" size="{_f((TUBE_RADIUS, HALF - TUBE_RADIUS))}" '
            f'rgba="0.85 0.9 1 0.7" {TUBE_ATTRS}/>\n'
            f'  <geom name="tube{i}/cap" type="cylinder" size="{_f((TUBE_RADIUS * 1.12, CAP_LENGTH / 2))}" '
            f'pos="0 0 {HALF - CAP_LENGTH / 2:.6g}" rgba="{cap}" contype="0" conaffinity="0"/>\n'
            "</body>"
        )
    marker = (
        f'<body name="hole_marker" pos="{_f((HOLES[FIXED_HOLE][0], HOLES[FIXED_HOLE][1], MARKER_Z))}" '
        'gravcomp="1">\n'
        '  <joint name="hole_marker_joint" type="free"/>\n'
        '  <inertial pos="0 0 0" mass="0.001" diaginertia="1e-7 1e-7 1e-7"/>\n'
        "</body>"
    )
    return "\n".join(
        [
            f'<body name="tray" pos="{_f((cx, cy, 0))}">',
            *tray,
            "</body>",
            f'<body name="rack" pos="{_f((RACK_CENTRE[0], RACK_CENTRE[1], 0))}">',
            *rack,
            "</body>",
            *tubes,
            marker,
        ]
    )


# ------------------------------------------------------------------------------ geometry


def _yaw_quat(yaw: float) -> np.ndarray:
    """A tube lying on its side with its cap towards (cos yaw, sin yaw, 0)."""
    return quat_mul(turn_about_z(np.rad2deg(yaw)), quat_axis_angle((0, 1, 0), 90))


def tube_axis(quat: np.ndarray) -> np.ndarray:
    """The unit axis (3,) of a tube from its bottom to its cap."""
    return rotate(quat, np.array([0.0, 0.0, 1.0]))


def tube_bottom(pose: np.ndarray) -> np.ndarray:
    """The lowest point of a tube's axis (3,) (its bottom's inside)."""
    return pose[:3] - HALF * tube_axis(pose[3:])


def _segment_distance(p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray) -> float:
    """Least distance between 2-D segments p0p1 and q0q1 (sampled finely)."""
    s = np.linspace(0, 1, 27)[:, None]
    a = p0 + s * (p1 - p0)
    b = q0 + s * (q1 - q0)
    return float(np.min(np.linalg.norm(a[:, None] - b[None], axis=-1)))


def _sample_tubes(rng: np.random.Generator) -> list[tuple[np.ndarray, float]]:
    """(centre (2,), cap yaw) of each tube, the target first: each drawn until it fits (inside the
    tray, 1 cm from every tube before it, out of the target's grasp box; the target's grasp box
    inside the walls), the whole layout drawn again if a tube does not fit in 200 draws."""
    margin = TUBE_RADIUS + 0.006  # the tubes' ends from the walls
    lo = np.array([TRAY_X[0], TRAY_Y[0]]) + margin
    hi = np.array([TRAY_X[1], TRAY_Y[1]]) - margin
    while True:
        tubes: list[tuple[np.ndarray, float]] = []
        for i in range(N_TUBES):
            for _ in range(200):
                yaw = np.pi + rng.uniform(-YAW_SPREAD, YAW_SPREAD)  # cap towards -x
                c = np.array([np.cos(yaw), np.sin(yaw)])
                span = np.abs(HALF * c)
                centre = rng.uniform(lo + span, hi - span)
                if i == 0:
                    fits = _grasp_in_tray(centre, c, lo - margin + 0.004, hi + margin - 0.004)
                else:
                    fits = _clear_of_grasp(tubes[0], centre, c) and all(
                        _segment_distance(centre - HALF * c, centre + HALF * c, o - HALF * oc, o + HALF * oc)
                        > 2 * TUBE_RADIUS + MIN_GAP
                        for o, oyaw in tubes
                        for oc in [np.array([np.cos(oyaw), np.sin(oyaw)])]
                    )
                if fits:
                    tubes.append((centre, yaw))
                    break
            else:
                break
        if len(tubes) == N_TUBES:
            return tubes


def _grasp_in_tray(centre: np.ndarray, c: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> bool:
    """Whether the box the open right fingers sweep around the grasp of a target at ``centre``
    along ``c`` lies inside ``lo`` .. ``hi`` (clear of the walls)."""
    across = np.array([-c[1], c[0]])
    grasp = centre + (GRASP_FROM_BOTTOM - HALF) * c
    corners = np.array(
        [grasp + a * CLEAR_ALONG * c + b * CLEAR_ACROSS * across for a in (-1, 1) for b in (-1, 1)]
    )
    return bool(np.all(corners > lo) and np.all(corners < hi))


def _clear_of_grasp(target: tuple[np.ndarray, float], centre: np.ndarray, c: np.ndarray) -> bool:
    """Whether a tube at ``centre`` along ``c`` stays out of the target's grasp box."""
    t_centre, t_yaw = target
    tc = np.array([np.cos(t_yaw), np.sin(t_yaw)])
    across = np.array([-tc[1], tc[0]])
    grasp = t_centre + (GRASP_FROM_BOTTOM - HALF) * tc
    pts = centre + np.linspace(-HALF, HALF, 27)[:, None] * c - grasp  # (27, 2)
    along, side = pts @ tc, pts @ across
    inside = (np.abs(along) < CLEAR_ALONG + TUBE_RADIUS) & (np.abs(side) < CLEAR_ACROSS + TUBE_RADIUS)
    return not inside.any()


def _tilt(axis: np.ndarray) -> float:
    """Degrees between a tube's axis and upright."""
    return float(np.rad2deg(np.arccos(np.clip(axis[2], -1.0, 1.0))))


# ------------------------------------------------------------------------------ stages


class TubeArrangementProgress(Progress):
    """Latched stages of one episode; the designated hole is read from the scene's hole marker."""

    def __init__(self, task: TubeArrangementTask, physics: Any) -> None:
        super().__init__(task, physics)
        model = physics.model
        self._adr = {
            j: model.jnt_qposadr[model.name2id(j, "joint")]
            for j in [*(f"tube{i}_joint" for i in range(N_TUBES)), "hole_marker_joint"]
        }
        marker = self._pose(physics, "hole_marker_joint")
        self.hole_index = int(np.argmin(np.linalg.norm(HOLES - marker[:2], axis=1)))
        self.hole = HOLES[self.hole_index]
        self.start = {i: self._pose(physics, f"tube{i}_joint")[:3].copy() for i in range(N_TUBES)}
        self.displacement = np.zeros(N_TUBES)  # the largest so far, per tube (the target's unused)
        self.wrong_hole: int | None = None  # another hole the target went into
        scene = [n for n in GeomSets.prefixed(model, "tray/")] + ["table"]
        self.geoms = GeomSets(
            model,
            {"left": FINGERS["left"], "right": FINGERS["right"], "target": ["tube0"], "support": scene},
        )

    def _pose(self, physics: Any, joint: str) -> np.ndarray:
        adr = self._adr[joint]
        return physics.data.qpos[adr : adr + 7]

    def reached(self, stage: int, physics: Any) -> bool:
        pose = self._pose(physics, "tube0_joint")
        if stage <= 2:
            pairs = self.geoms.pairs(physics)
            off = not self.geoms.touching(pairs, "target", "support") and pose[2] > self.start[0][2] + 0.02
            right = self.geoms.touching(pairs, "target", "right")
            if stage == 1:
                return off and right
            return off and not right and self.geoms.touching(pairs, "target", "left")
        axis = tube_axis(pose[3:])
        bottom = pose[:3] - HALF * axis
        offset = float(np.linalg.norm(bottom[:2] - self.hole))
        if stage == 3:
            return offset < 0.01 and RACK_TOP < bottom[2] < RACK_TOP + 0.05 and _tilt(axis) < 15
        return bottom[2] < RACK_TOP and offset < HOLE_RADIUS and _tilt(axis) < 10 and not self.knocked

    def observe(self, physics: Any) -> None:
        for i in range(1, N_TUBES):
            d = float(np.linalg.norm(self._pose(physics, f"tube{i}_joint")[:3] - self.start[i]))
            self.displacement[i] = max(self.displacement[i], d)
        bottom = tube_bottom(self._pose(physics, "tube0_joint"))
        if bottom[2] < RACK_TOP:
            near = np.linalg.norm(HOLES - bottom[:2], axis=1)
            hole = int(np.argmin(near))
            if hole != self.hole_index and near[hole] < HOLE_RADIUS:
                self.wrong_hole = hole

    @property
    def knocked(self) -> bool:
        return bool((self.displacement > KNOCK).any())

    def metrics(self) -> dict[str, float]:
        return {
            "others_max_displacement_cm": round(100 * float(self.displacement.max()), 2),
            "knocked_tubes": int((self.displacement > KNOCK).sum()),
        }

    def failure(self) -> str | None:
        if self.knocked:
            # a category, for the reports' histogram of causes; how far: the episode's metrics
            return f"knocked another tube (moved over {100 * KNOCK:g} cm)"
        if self.wrong_hole is not None:
            return (
                f"put the tube in the {ORDINALS[self.wrong_hole]} hole, not the {ORDINALS[self.hole_index]}"
            )
        return None


# ------------------------------------------------------------------------------ the plan

_DOWN_R = pitched("right", 90)  # right fingers straight down (jaws along y, pads along x)
_DOWN_L = pitched("left", 60)  # left fingers pitched down towards the right arm (jaws along y)
_FINGERS_L = rotate(_DOWN_L, np.array([1.0, 0.0, 0.0]))  # the direction the left fingers point
_LEVEL_R = np.array([1.0, 0.0, 0.0, 0.0])  # right fingers level towards the left arm
GRASP_ABOVE_AXIS = 0.012  # the right grasp point above a lying tube's axis
HANDOVER = np.array([0.03, 0.5, 0.12])  # the right grasp point holding the tube upright
LEFT_FROM_TOP = 0.03  # the left grasp point this far below the tube's top
ABOVE = 0.025  # the tube's bottom this far above the socket's top before it goes in
OPEN = 0.6  # opening for the grasps (about 4 cm between the fingers)
CHECKS = (225, 315, 390)  # the left grasp; the carry to the hole; the last re-aim above it
EPISODE_LEN = 500


def _yawed(q: np.ndarray, yaw_deg: float) -> np.ndarray:
    return quat_mul(turn_about_z(yaw_deg), q)


class TubeArrangementTask(LabTask):
    """Task 2 (``tube_arrangement``) and, with ``prompted_hole``, its variant whose hole is drawn
    from the seed and named in the prompt (``tube_arrangement_hole``)."""

    def __init__(self, name: str, prompted_hole: bool) -> None:
        self.prompted_hole = prompted_hole
        self.per_episode_prompts = prompted_hole  # the prompt names the episode's hole
        self.spec = scenes.TaskSpec(
            name,
            tuple(f"tube{i}_joint" for i in range(N_TUBES)),
            EPISODE_LEN,
            ("target grasped", "handed over", "above the hole", "inserted upright"),
            CHECKS,
            lab=True,
        )
        self.objects_xml = _objects_xml()
        self.prompts = {
            "irrelevant": IRRELEVANT_PROMPT,
            "concise": "set the tube.",
            "detailed": (
                "pick up the tube placed in the box with right hand, receive it with left hand, "
                "and place it in the tube rack."
            ),
        }

    # ------------------------------------------------------------------ episode
    def target_hole(self, seed: int) -> int:
        """The designated hole of ``seed``'s episode, 0-based from the robot's left."""
        if not self.prompted_hole:
            return FIXED_HOLE
        return int(np.random.default_rng([int(seed), 0x686F6C65]).integers(N_HOLES))

    def prompt_variants(self, seed: int | None = None) -> dict[str, str]:
        if not self.prompted_hole:
            return dict(self.prompts)
        hole = "the designated hole" if seed is None else f"the {ORDINALS[self.target_hole(seed)]} hole"
        return {
            "irrelevant": IRRELEVANT_PROMPT,
            "concise": f"set the tube in {hole}.",
            "detailed": (
                "pick up the tube placed in the box with right hand, receive it with left hand, "
                f"and place it in {hole} of the tube rack."
            ),
        }

    def sample_poses(self, seed: int) -> dict[str, np.ndarray]:
        rng = np.random.default_rng([int(seed), 0x74756265])
        poses = {}
        for i, (centre, yaw) in enumerate(_sample_tubes(rng)):
            poses[f"tube{i}_joint"] = np.concatenate([[*centre, TRAY_FLOOR + TUBE_RADIUS], _yaw_quat(yaw)])
        hole = HOLES[self.target_hole(seed)]
        poses["hole_marker_joint"] = np.array([hole[0], hole[1], MARKER_Z, 1.0, 0.0, 0.0, 0.0])
        return poses

    def progress(self, physics: Any) -> TubeArrangementProgress:
        return TubeArrangementProgress(self, physics)

    # ------------------------------------------------------------------ expert
    def plan(
        self,
        poses: dict[str, np.ndarray],
        start: dict[str, Pose],
        looks: dict[int, dict[str, np.ndarray]],
        approach: dict[str, np.ndarray],
    ) -> dict[str, list[Waypoint]]:
        (l0, lq0), (r0, rq0) = start["left"], start["right"]
        target = poses["tube0_joint"]
        c = tube_axis(target[3:])
        yaw = np.rad2deg(np.arctan2(c[1], c[0])) - 180.0  # the right fingers' heading from -x
        yaw = (yaw + 180.0) % 360.0 - 180.0
        grip_r = target[:3] + (GRASP_FROM_BOTTOM - HALF) * c + v(0, 0, GRASP_ABOVE_AXIS)
        q_grip_r = _yawed(_DOWN_R, yaw)
        lift_r = grip_r + v(0, 0, 0.08)
        hole = HOLES[int(np.argmin(np.linalg.norm(HOLES - poses["hole_marker_joint"][:2], axis=1)))]

        c1, c2, c3 = CHECKS
        # the tube held upright at the hand-over: planned, its axis 1.2 cm past the right grasp point
        top = HANDOVER + v(-GRASP_ABOVE_AXIS, 0, TUBE_LENGTH - GRASP_FROM_BOTTOM)
        grip_l = top - v(0, 0, LEFT_FROM_TOP)
        wait_l = grip_l - 0.07 * _FINGERS_L  # 7 cm back along the fingers, open
        if c1 in looks:  # where the tube's top really is, plus the left hand's lag
            tube = looks[c1]["tube0_joint"]
            seen_top = tube[:3] + HALF * tube_axis(tube[3:])
            grip_l = seen_top - v(0, 0, LEFT_FROM_TOP) + (wait_l - looks[c1]["left"][:3])
        # carry the tube's bottom above the hole, upright (re-aimed at c2 with what the hand holds,
        # again at c3), then lower it onto the rack's plate
        above = np.array([hole[0], hole[1], RACK_TOP + ABOVE])
        down = np.array([hole[0], hole[1], RACK_PLATE + 0.004])
        q_above, p_above = _DOWN_L, above + (grip_l - top) + v(0, 0, TUBE_LENGTH)  # planned: held upright
        q_in, p_fine, p_in = q_above, p_above, p_above + (down - above)
        if c2 in looks:
            q_above, p_above = _aim(looks[c2], _DOWN_L, grip_l, above)
            q_in, p_fine = q_above, p_above
            p_in = p_above + (down - above)
        if c3 in looks:
            q_in, p_fine = _aim(looks[c3], q_above, p_above, above)
            p_in = p_fine + (down - above)
        right = [
            wp(0, r0, rq0, 0.0),
            wp(70, grip_r + v(0, 0, 0.08) + approach["right"], q_grip_r, OPEN),  # above the target
            wp(105, grip_r, q_grip_r, OPEN),  # fingers around it
            wp(125, grip_r, q_grip_r, 0.0),  # grasp
            wp(150, lift_r, q_grip_r, 0.0),  # lift it clear of the others
            wp(215, HANDOVER, _LEVEL_R, 0.0),  # to the hand-over point, turning it upright
            wp(295, HANDOVER, _LEVEL_R, 0.0),  # until the left hand holds it
            wp(310, HANDOVER, _LEVEL_R, 1.0),  # let go
            wp(340, HANDOVER + v(0.1, 0, 0.03), _LEVEL_R, 1.0),  # back off
            wp(EPISODE_LEN, HANDOVER + v(0.1, 0, 0.03), _LEVEL_R, 1.0),
        ]
        left = [
            wp(0, l0, lq0, 0.0),
            wp(150, wait_l, _DOWN_L, OPEN),  # up and left of the tube's top, open
            wp(c1, wait_l, _DOWN_L, OPEN),
            wp(260, grip_l, _DOWN_L, OPEN),  # fingers around its upper end
            wp(280, grip_l, _DOWN_L, 0.0),  # grasp
            wp(c2, grip_l, _DOWN_L, 0.0),  # while the right hand lets go
            wp(375, p_above, q_above, 0.0),  # its bottom above the hole
            wp(405, p_fine, q_in, 0.0),
            wp(445, p_in, q_in, 0.0),  # lower it in
            wp(460, p_in, q_in, 1.0),  # let go
            wp(490, p_in + v(0, 0, 0.08), q_in, 1.0),  # back off upwards
            wp(EPISODE_LEN, p_in + v(0, 0, 0.08), q_in, 1.0),
        ]
        return {"left": left, "right": right}


def _aim(look: dict[str, np.ndarray], quat: np.ndarray, planned: np.ndarray, bottom: np.ndarray) -> tuple:
    """The left hand's pose (quat, grasp point) that puts the held tube's bottom at ``bottom``,
    upright, from what ``look`` saw (the hand then planned at ``planned`` with ``quat``)."""
    tube = look["tube0_joint"]
    axis = tube_axis(tube[3:])
    turn = rotation_between(axis, np.array([0.0, 0.0, 1.0]))
    held = rotate(turn, tube[:3] - HALF * axis - look["left"][:3])  # the bottom from the grasp point
    lag = planned - look["left"][:3]
    return quat_mul(turn, quat), bottom - held + lag


TASK = TubeArrangementTask("tube_arrangement", prompted_hole=False)
TASK_HOLE = TubeArrangementTask("tube_arrangement_hole", prompted_hole=True)
