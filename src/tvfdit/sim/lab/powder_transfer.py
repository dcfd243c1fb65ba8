"""Task 3 of the paper, powder transfer: the left hand holds a test tube, the right hand scoops
granules from a bowl with a spoon and pours them into the tube.

Objects (metres; world frame: x to the right arm, y away from the robots' bases, z up):

- a wide-mouth test tube (a 50 mL centrifuge tube: bore radius 12 mm, 2.5 mm wall, 11 cm long),
  standing upright in a heavy holder (a plate with a ring, 2 mm clearance) at a seeded place left
  of centre;
- a spoon lying on the table right of centre (a lab scoop: a dish 36 x 26 mm inside with 14 mm
  walls on three sides and an open tip towards -x, a neck rising to a 9 cm box handle, 22 mm wide,
  about 3 cm above the dish, a foot under its end), seeded place, its handle pointing at the right
  arm's shoulder within a seeded +-6 degrees (so that the right hand grasps it in the arm's own
  vertical plane, with no forearm roll);
- a heavy rectangular bowl (130 x 52 mm inside, 18 mm walls: 10 mm on either side of the spoon's
  dish, so that it cannot clip a wall) at a seeded place behind the spoon, holding
  :data:`N_GRANULES` granules: rigid spheres of radius 3.5 mm (0.3 g) on three damped slide
  joints each instead of a free joint (they slide but never roll, like a powder, and come to rest;
  120 degrees of freedom instead of 240: a 20 ms control step takes about 5 ms, not 7.7), a jittered lattice
  in the bowl's far (-x) part, settled in a small model of the bowl alone
  (:func:`settled_granules`), so that the episode starts at rest.

Resting objects sleep (MuJoCo's island sleeping, below 1 mm/s): the granules at rest in the bowl,
the spoon and the tube cost no solver time until a hand or the spoon touches them, which wakes
them (a step at the start pose takes about 1 ms instead of 5.1: `tvfdit bench sim`).

Collisions: the task's bodies stand on an invisible floor box at the table's top (box contacts are
stable, the table's mesh is excluded for them). Granules collide only with each other, the floor,
the bowl, the spoon and the tube (contype/conaffinity bit 2; never with the arms) with condim 3
(their ``priority`` makes their own condim and friction win).

Stages (latched, in order): tube held (both left fingers on the tube, its bottom above the
holder), spoon grasped (both right fingers on it, lifted), granules on the spoon (at least
:data:`MIN_SCOOPED` inside the dish, above the bowl's rim), spoon over the tube (the dish within
3 cm of the tube's axis, above its mouth), poured (at least :data:`POURED_FRACTION` of the most
granules seen on the lifted spoon are inside the tube's bore, below its rim).

Plan: each hand comes down straight on its grasp from 9-10 cm above it (the approach point before
that carries the demo's approach noise). The left hand (fingers pitched 30 degrees down, from -x)
grasps the tube, lifts it out of the holder and holds it upright at :data:`HOLD`; the right hand
(pitched 45 degrees) grasps the spoon's handle and lifts it. At the first check both grasps are
seen, and every later pose is planned as a pose of the held object (the hand follows through the
grasp it really has): the spoon goes over the bowl tilted 25 degrees tip down and waits there until
the hand has settled; a second check sees it and re-aims the scoop at the bowl's centreline; the tip
goes down just short of the granules, 0.5 mm above the bowl's floor (the arm's compliance lets it
ride up over the granules), pushes them slowly to the far wall, turns tip up against that wall in
four quick moves, the tip rising so that the dish's back edge clears the floor
(:func:`_tip_clear`), lifts and carries them over the tube (:func:`_spoon_path`); at the later checks
the tube's mouth and the spoon in the hand are seen again, the spoon's tip is aimed just over the
mouth and the spoon tilts to 30 degrees about its tip to pour, re-aimed twice on the way.
"""

from __future__ import annotations

from functools import cache
from typing import Any

import mujoco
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

# ------------------------------------------------------------------------------ geometry

TUBE_BORE, TUBE_WALL, TUBE_LEN = 0.012, 0.0025, 0.11  # a 50 mL tube: 29 mm outside
HOLDER_BORE, HOLDER_HEIGHT = 0.0165, 0.035  # the holder ring's inside radius, top above the table
N_GRANULES, GRANULE_R, GRANULE_MASS = 40, 0.0035, 0.0003
BOWL_IN = (0.065, 0.026)  # half inside length (x) and width (y) of the bowl: 130 x 52 mm
BOWL_WALL, BOWL_FLOOR, BOWL_HEIGHT = 0.003, 0.004, 0.022  # thicknesses; rim above the table
DISH_IN = (0.018, 0.013)  # half inside length and width of the spoon's dish: 36 x 26 mm
DISH_WALL, DISH_FLOOR, DISH_RIM = 0.0025, 0.002, 0.014
SPOON_TIP = np.array([-DISH_IN[0], 0.0, 0.0])  # the dish floor's front edge, in the spoon frame
HANDLE_HALF, HANDLE_X, HANDLE_Z = (0.045, 0.011, 0.008), 0.088, 0.028  # the handle box: 22 mm wide
SPOON_GRASP = np.array([0.09, 0.0, 0.031])  # the grasp point on the handle, in the spoon frame
MIN_SCOOPED = 4  # granules on the lifted spoon for stage 3
POURED_FRACTION = 0.5  # of the scooped granules inside the tube for success
RIGHT_SHOULDER = (0.469, 0.5)  # the right arm's waist axis (x, y) in the ALOHA scene
YAW_NOISE = 6.0  # degrees: the spoon's yaw about its bearing to the right shoulder
HOLD = np.array([-0.06, 0.5, 0.15])  # the left grasp point while the tube is held
TUBE_GRASP_BELOW_MOUTH = 0.035  # the left hand holds the tube this far below its mouth

_OBJ = 'contype="2" conaffinity="3" condim="3" friction="1 0.005 0.0001" solref="0.005 1"'
# where a finger holds: a pad's torsional friction (the contact patch's radius, m) keeps the held
# object from turning about the jaws' axis (the fingers' own 0.005 lets the spoon's dish swing down)
_HELD = _OBJ.replace('friction="1 0.005 0.0001"', 'friction="1 0.05 0.0001"')
_GRANULE = (
    f'type="sphere" size="{GRANULE_R}" contype="2" conaffinity="2" condim="3" priority="1" '
    'friction="0.6 0.005 0.0001" solref="0.005 1" rgba="0.95 0.8 0.2 1"'
)


def _box(
    name: str,
    half: tuple[float, ...],
    pos: tuple[float, ...],
    rgba: str,
    quat: str = "1 0 0 0",
    attrs: str = _OBJ,
) -> str:
    return f'<geom name="{name}" type="box" size="{_f(half)}" pos="{_f(pos)}" quat="{quat}" rgba="{rgba}" {attrs}/>'


def _bowl_geoms() -> str:
    (lx, ly), w, fl, h = BOWL_IN, BOWL_WALL, BOWL_FLOOR, BOWL_HEIGHT
    rgba = "0.25 0.35 0.6 1"
    wall_h = (h - fl) / 2  # the walls stand on the floor box (body origin: the table's top)
    zc = fl + wall_h - 0.0005  # 0.5 mm into the floor, clear of the table
    return "\n".join(
        [
            _box("bowl/floor", (lx + w, ly + w, fl / 2), (0, 0, fl / 2), rgba),
            _box("bowl/wall_x-", (w / 2, ly + w, wall_h), (-lx - w / 2, 0, zc), rgba),
            _box("bowl/wall_x+", (w / 2, ly + w, wall_h), (lx + w / 2, 0, zc), rgba),
            _box("bowl/wall_y-", (lx, w / 2, wall_h), (0, -ly - w / 2, zc), rgba),
            _box("bowl/wall_y+", (lx, w / 2, wall_h), (0, ly + w / 2, zc), rgba),
        ]
    )


def _spoon_geoms() -> str:
    (lx, ly), w, fl, rim = DISH_IN, DISH_WALL, DISH_FLOOR, DISH_RIM
    rgba = "0.75 0.75 0.78 1"
    neck_from, neck_to = (
        np.array([lx + w, 0.0, 0.006]),
        np.array([HANDLE_X - HANDLE_HALF[0], 0.0, HANDLE_Z]),
    )
    d = neck_to - neck_from
    neck_angle = np.degrees(np.arctan2(d[2], d[0]))
    neck_q = _f(quat_axis_angle((0, 1, 0), -neck_angle))
    half_len = lx + w / 2  # the floor and side walls run from the tip to the back wall's back
    hz = HANDLE_Z
    foot_h = (hz - HANDLE_HALF[2] + fl) / 2  # a foot under the handle's end, down to the floor's bottom
    return "\n".join(
        [
            _box("spoon/floor", (half_len, ly + w, fl / 2), (w / 2, 0, -fl / 2), rgba),
            _box("spoon/wall_y-", (half_len, w / 2, rim / 2), (w / 2, -ly - w / 2, rim / 2), rgba),
            _box("spoon/wall_y+", (half_len, w / 2, rim / 2), (w / 2, ly + w / 2, rim / 2), rgba),
            _box("spoon/back", (w / 2, ly + w, rim / 2), (lx + w / 2, 0, rim / 2), rgba),
            _box(
                "spoon/neck", (np.linalg.norm(d) / 2 + 0.002, 0.005, 0.003), (neck_from + d / 2), rgba, neck_q
            ),
            _box("spoon/handle", HANDLE_HALF, (HANDLE_X, 0, hz), "0.2 0.5 0.3 1", attrs=_HELD),
            _box(
                "spoon/foot",
                (0.004, 0.008, foot_h),
                (HANDLE_X + HANDLE_HALF[0] - 0.004, 0, -fl + foot_h),
                rgba,
            ),
        ]
    )


def _holder_geoms() -> str:
    rgba = "0.55 0.4 0.3 1"
    plate = _box("holder/plate", (0.028, 0.028, 0.003), (0, 0, 0.003), rgba)
    ring_len = HOLDER_HEIGHT - 0.006
    ring = tube_geoms("holder", HOLDER_BORE, 0.004, ring_len, 8, rgba, bottom=False, attrs=_OBJ)
    # the ring stands on the plate (tube_geoms centres it on its body's origin)
    return f'{plate}\n<body name="holder_ring" pos="0 0 {0.006 + ring_len / 2:.6g}">\n{ring}\n</body>'


def _tube_geoms() -> str:
    rgba = "0.85 0.9 1 0.55"
    walls = tube_geoms("tube", TUBE_BORE, TUBE_WALL, TUBE_LEN, 12, rgba, bottom=False, attrs=_HELD)
    half = 0.0095  # a square bottom inside the ring (corners 13.4 mm out), 2 mm below the walls
    bottom = _box("tube/bottom", (half, half, 0.002), (0, 0, -TUBE_LEN / 2 + 0.0005), rgba)
    return walls + "\n" + bottom


def _granule_bodies() -> str:
    inertia = 0.4 * GRANULE_MASS * GRANULE_R**2
    return "\n".join(
        f'<body name="granule_{i}">'
        f'<joint name="granule_{i}_joint" type="slide" axis="1 0 0" damping="1e-4"/>'
        f'<joint name="granule_{i}_y" type="slide" axis="0 1 0" damping="1e-4"/>'
        f'<joint name="granule_{i}_z" type="slide" axis="0 0 1" damping="1e-4"/>'
        f'<inertial pos="0 0 0" mass="{GRANULE_MASS}" diaginertia="{_f((inertia,) * 3)}"/>'
        f'<geom name="granule_{i}" {_GRANULE}/></body>'
        for i in range(N_GRANULES)
    )


_FLOOR = (
    '<geom name="powder_floor" type="box" size="0.5 0.45 0.005" pos="0 0.6 -0.005" group="3" '
    'contype="2" conaffinity="2" condim="3" friction="1 0.005 0.0001" rgba="0 0 0 0"/>'
)

OBJECTS_XML = f"""
        {_FLOOR}
        <body name="tube_holder" pos="-0.15 0.55 0">
            <joint name="holder_joint" type="free" frictionloss="0.01"/>
            <inertial pos="0 0 0.01" mass="0.5" diaginertia="0.0002 0.0002 0.0002"/>
            {_holder_geoms()}
        </body>
        <body name="tube" pos="-0.15 0.55 0.06">
            <joint name="tube_joint" type="free" frictionloss="0.001"/>
            <inertial pos="0 0 -0.01" mass="0.015" diaginertia="1.6e-5 1.6e-5 3e-6"/>
            {_tube_geoms()}
        </body>
        <body name="spoon" pos="0.15 0.45 0.002">
            <joint name="spoon_joint" type="free" frictionloss="0.001"/>
            <inertial pos="0.085 0 0.026" mass="0.04" diaginertia="1e-5 6e-5 6e-5"/>
            {_spoon_geoms()}
        </body>
        <body name="powder_bowl" pos="0.05 0.62 0">
            <joint name="bowl_joint" type="free" frictionloss="0.01"/>
            <inertial pos="0 0 0.006" mass="1.0" diaginertia="0.0008 0.0015 0.002"/>
            {_bowl_geoms()}
        </body>
        {_granule_bodies()}
"""

EXTRA_XML = """
    <option jacobian="sparse" sleep_tolerance="1e-3"><flag sleep="enable"/></option>
    <contact>
        <exclude body1="table" body2="tube_holder"/>
        <exclude body1="table" body2="tube"/>
        <exclude body1="table" body2="spoon"/>
        <exclude body1="table" body2="powder_bowl"/>
    </contact>
    <visual><quality numslices="10" numstacks="6"/></visual>
"""


# ------------------------------------------------------------------------------ granules

SETTLE_STEPS = 250  # 0.5 s of 2 ms physics steps: the lattice has come to rest
_LATTICE = (5, 4, 2)  # granules along x, y, and layers of the jittered start lattice (40 slots)
_PITCH = (0.0082, 0.0076)  # its spacing in x and y (> one granule's 7 mm; 4 across fit the dish)


@cache
def _settle_model() -> mujoco.MjModel:
    """The bowl (fixed, its origin at the world's) on a floor with the granules: where they come to
    rest does not depend on the rest of the scene."""
    xml = f"""<mujoco><option timestep="0.002"/><worldbody>{_FLOOR.replace('pos="0 0.6', 'pos="0 0')}
    <body name="powder_bowl">{_bowl_geoms()}</body>{_granule_bodies()}</worldbody></mujoco>"""
    return mujoco.MjModel.from_xml_string(xml)


def settled_granules(seed: int) -> np.ndarray:
    """(N, 3) resting granule centres in the bowl's frame for ``seed``: a jittered lattice in the
    bowl's far (-x) part, dropped and settled (:data:`SETTLE_STEPS`)."""
    rng = np.random.default_rng([seed, 0x706F7764])
    nx, ny, nz = _LATTICE
    grid = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij"), -1).reshape(
        -1, 3
    )
    slots = grid[np.sort(rng.choice(len(grid), N_GRANULES, replace=False))]
    x0 = -BOWL_IN[0] + GRANULE_R + 0.001  # against the far wall
    centres = np.stack(
        [
            x0 + slots[:, 0] * _PITCH[0],
            (slots[:, 1] - (ny - 1) / 2) * _PITCH[1],
            BOWL_FLOOR + GRANULE_R + 0.0005 + slots[:, 2] * _PITCH[0],
        ],
        -1,
    )
    centres[:, :2] += rng.uniform(-0.0002, 0.0002, (N_GRANULES, 2))  # gaps >= 0.2 mm: never overlapping
    model = _settle_model()
    data = mujoco.MjData(model)
    data.qpos.reshape(N_GRANULES, 3)[:] = centres
    mujoco.mj_step(model, data, SETTLE_STEPS)
    return data.qpos.reshape(N_GRANULES, 3).copy()


# ------------------------------------------------------------------------------ poses


def _compose(a: Pose, b: Pose) -> Pose:
    """Pose ``b`` given in frame ``a``, in the world: (p_a + R_a p_b, q_a q_b)."""
    return a[0] + rotate(a[1], b[0]), quat_mul(a[1], b[1])


def _inverse(a: Pose) -> Pose:
    q_inv = a[1] * np.array([1.0, -1, -1, -1])
    return -rotate(q_inv, a[0]), q_inv


def _pose(x: np.ndarray) -> Pose:
    return np.asarray(x[:3], dtype=np.float64), np.asarray(x[3:7], dtype=np.float64)


def _spoon_at(tip: np.ndarray, tilt: float) -> Pose:
    """The spoon's pose with its tip at ``tip``, pointing to -x, tilted ``tilt`` degrees tip down."""
    q = quat_axis_angle((0, 1, 0), -tilt)
    return tip - rotate(q, SPOON_TIP), q


def _mouth(tube: Pose) -> np.ndarray:
    """The centre of the tube's mouth (3,)."""
    return tube[0] + rotate(tube[1], np.array([0, 0, TUBE_LEN / 2]))


# ------------------------------------------------------------------------------ stages

STAGES = ("tube held", "spoon grasped", "granules on the spoon", "spoon over the tube", "poured")
OVER_RADIUS = 0.03  # stage 4: the dish's centre this close to the tube's axis (horizontally)


class PowderProgress(Progress):
    """Stages of one episode, and the granules scooped and poured so far."""

    def __init__(self, task: LabTask, physics: Any) -> None:
        super().__init__(task, physics)
        model = physics.model
        self.sets = GeomSets(
            model,
            {
                "left0": [FINGERS["left"][0]],
                "left1": [FINGERS["left"][1]],
                "right0": [FINGERS["right"][0]],
                "right1": [FINGERS["right"][1]],
                "tube": GeomSets.prefixed(model, "tube/"),
                "spoon": GeomSets.prefixed(model, "spoon/"),
            },
        )
        self.granules = np.array([model.name2id(f"granule_{i}", "body") for i in range(N_GRANULES)])
        self.ids = {b: model.name2id(b, "body") for b in ("tube", "spoon", "powder_bowl")}
        self.scooped = 0  # the most granules seen on the lifted spoon
        self.in_tube = 0
        self._time = -1.0
        self._on_spoon, self._lifted = 0, False

    def _measure(self, physics: Any) -> None:
        """Granules on the spoon's dish and in the tube now (once per physics time)."""
        if physics.data.time == self._time:
            return
        self._time = physics.data.time
        xpos, xmat = physics.data.xpos, physics.data.xmat
        g = xpos[self.granules]  # (N, 3)
        s, t, b = (self.ids[k] for k in ("spoon", "tube", "powder_bowl"))
        local = (g - xpos[s]) @ xmat[s].reshape(3, 3)  # in the spoon's frame
        on = (np.abs(local[:, 0]) < DISH_IN[0]) & (np.abs(local[:, 1]) < DISH_IN[1])
        on &= (local[:, 2] > 0) & (local[:, 2] < DISH_RIM)
        self._on_spoon = int(on.sum())
        self._lifted = bool(xpos[s, 2] > xpos[b, 2] + BOWL_HEIGHT + 0.005)
        if self._lifted:
            self.scooped = max(self.scooped, self._on_spoon)
        local = (g - xpos[t]) @ xmat[t].reshape(3, 3)  # in the tube's frame
        inside = (np.hypot(local[:, 0], local[:, 1]) < TUBE_BORE) & (np.abs(local[:, 2]) < TUBE_LEN / 2)
        self.in_tube = int(inside.sum())

    def reached(self, stage: int, physics: Any) -> bool:
        self._measure(physics)
        data = physics.data
        if stage in (1, 2):
            side, obj = ("left", "tube") if stage == 1 else ("right", "spoon")
            pairs = self.sets.pairs(physics)
            held = all(self.sets.touching(pairs, f"{side}{i}", obj) for i in (0, 1))
            z = data.xpos[self.ids[obj], 2]
            lifted = z > TUBE_LEN / 2 + HOLDER_HEIGHT + 0.01 if stage == 1 else z > DISH_FLOOR + 0.01
            return held and lifted
        if stage == 3:
            return self._lifted and self._on_spoon >= MIN_SCOOPED
        if stage == 4:
            s, t = self.ids["spoon"], self.ids["tube"]
            mouth = _mouth((data.xpos[t], data.xquat[t]))
            dish = data.xpos[s]
            return bool(np.hypot(*(dish[:2] - mouth[:2])) < OVER_RADIUS and dish[2] > mouth[2])
        return self.scooped >= MIN_SCOOPED and self.in_tube >= POURED_FRACTION * self.scooped

    def observe(self, physics: Any) -> None:
        self._measure(physics)

    def metrics(self) -> dict[str, float]:
        fraction = self.in_tube / self.scooped if self.scooped else 0.0
        return {"scooped": self.scooped, "in_tube": self.in_tube, "transferred_fraction": fraction}

    def failure(self) -> str | None:
        if self.stage >= self.task.spec.max_reward:
            return None
        if self.stage >= 2 and self.scooped < MIN_SCOOPED:
            # categories, for the reports' histogram of causes; the counts are the episode's metrics
            return "nothing scooped" if self.scooped == 0 else f"too few scooped (under {MIN_SCOOPED})"
        if self.stage >= 4:
            return f"spilled (under {POURED_FRACTION:.0%} reached the tube)"
        return None


# ------------------------------------------------------------------------------ the plan

# both objects in hand; the spoon settled above the bowl; over the tube, before pouring; twice while it tilts
ABOVE_BOWL = 262  # the check with the spoon held still above the bowl
CHECKS = (200, ABOVE_BOWL, 455, 495, 515)
EPISODE_LEN = 595
_Q_LEFT = pitched("left", 30)  # fingers 30 degrees down, from -x: the tube's side
_Q_RIGHT = pitched("right", 45)
SCOOP_TILT, CARRY_TILT, POUR_TILT = 25.0, -8.0, 30.0  # spoon tilts, degrees tip down (the hand
# pitches 45 + tilt: 90 is the wrist's singularity, past which the mocap scene's weld blows up)


def _tip_clear(tilt: float) -> float:
    """The tip's height above the bowl's bottom at which the spoon tilted ``tilt`` degrees tip down
    (negative: tip up) just clears the bowl's floor: the dish's back edge 1 mm above it, and never
    lower than the scoop's own height."""
    back = 2 * DISH_IN[0] + DISH_WALL  # the dish's back bottom edge, behind the tip
    a = np.radians(tilt)
    return max(BOWL_FLOOR + 0.0015, BOWL_FLOOR + 0.001 + DISH_FLOOR * np.cos(a) - back * np.sin(a))


def _spoon_path() -> list[tuple[int, str, np.ndarray, float]]:
    """The spoon's path after the first check: (step, ``"bowl"`` or ``"mouth"``, its tip's offset
    from the bowl's centre or the tube mouth's, tilt in degrees tip down). It waits above the
    bowl until the hand has settled (the check at :data:`ABOVE_BOWL` sees where the spoon really
    is and re-aims the scoop at the bowl's centreline). A tilt turns about the tip in several
    short moves (between two waypoints the hand goes straight, which would swing the tip); the
    granules roll off the tip towards -x, so it pours from just behind the mouth's centre, low."""
    floor, rim = BOWL_FLOOR + 0.0005, BOWL_HEIGHT
    enter, end = -0.016, -BOWL_IN[0] + 0.0015  # just short of the granules (slow, so low), the far end
    a = ABOVE_BOWL
    path = [
        (250, "bowl", v(enter, 0, rim + 0.03), SCOOP_TILT),  # over the bowl, tip down, slowly
        (a, "bowl", v(enter, 0, rim + 0.03), SCOOP_TILT),  # settled: seen and re-aimed
        (a + 20, "bowl", v(enter, 0, floor), SCOOP_TILT),  # tip at the bottom
        (a + 75, "bowl", v(end, 0, floor), SCOOP_TILT),  # push the granules to the far wall
        *(  # turn tip up against the far wall, quickly (a dish sloping tip down spills), its
            # tip rising so that the dish's back edge stays just above the bowl's floor
            (a + 75 + 5 * k, "bowl", v(end, 0, _tip_clear(tilt)), tilt)
            for k in (1, 2, 3, 4)
            for tilt in [SCOOP_TILT + (CARRY_TILT - SCOOP_TILT) * k / 4]
        ),
        (a + 105, "bowl", v(end, 0, floor + 0.008), CARRY_TILT),
        (a + 135, "bowl", v(end, 0, rim + 0.04), CARRY_TILT),  # lift, tip up
        (a + 185, "mouth", v(0.008, 0, 0.025), CARRY_TILT),  # over the tube
        (CHECKS[2], "mouth", v(0.008, 0, 0.025), CARRY_TILT),
        (CHECKS[2] + 20, "mouth", v(0.008, 0, 0.006), CARRY_TILT),  # aimed at the mouth seen
    ]
    for t in range(CHECKS[2] + 30, CHECKS[2] + 101, 10):  # pour
        k = (t - CHECKS[2] - 20) / 80
        path.append((t, "mouth", v(0.008, 0, 0.006), CARRY_TILT + (POUR_TILT - CARRY_TILT) * k))
    path += [
        (CHECKS[2] + 115, "mouth", v(0.008, 0, 0.006), POUR_TILT),
        (EPISODE_LEN, "mouth", v(0.05, 0, 0.05), POUR_TILT),
    ]
    return path


def _tube_grasp(tube: Pose) -> Pose:
    """The left hand's grasp on the standing tube: on its axis, below its mouth."""
    return _mouth(tube) - v(0, 0, TUBE_GRASP_BELOW_MOUTH), _Q_LEFT


def _spoon_grasp(spoon: Pose) -> Pose:
    """The right hand's grasp on the handle, turned with the spoon's yaw."""
    x = rotate(spoon[1], v(1, 0, 0))
    return _compose(spoon, (SPOON_GRASP, np.array([1.0, 0, 0, 0])))[0], quat_mul(
        turn_about_z(np.degrees(np.arctan2(x[1], x[0]))), _Q_RIGHT
    )


class PowderTransfer(LabTask):
    spec = scenes.TaskSpec(
        "powder_transfer", ("tube_joint", "spoon_joint"), EPISODE_LEN, STAGES, CHECKS, lab=True,
        expert_revision=1,  # 1: the spoon's handle points at the right shoulder; resting objects sleep
    )  # fmt: skip
    objects_xml = OBJECTS_XML
    extra_xml = EXTRA_XML
    prompts = {  # noqa: RUF012  (LabTask's attribute: the paper's prompts, never mutated)
        "irrelevant": IRRELEVANT_PROMPT,
        "concise": "put powder into a tube.",
        "detailed": "take the tube with left hand and scoop up the powder with right hand and pour it into the tube.",
    }

    def sample_poses(self, seed: int) -> dict[str, np.ndarray]:
        rng = np.random.default_rng(seed)
        hx, hy = rng.uniform(-0.19, -0.13), rng.uniform(0.45, 0.58)
        sx, sy, yaw = rng.uniform(0.10, 0.15), rng.uniform(0.40, 0.48), rng.uniform(-YAW_NOISE, YAW_NOISE)
        # the handle points at the right arm's shoulder (give or take the noise): a hand that grasps
        # it along the arm's own vertical plane needs no forearm roll (a handle 20-30 degrees off
        # that plane sent the wrist over its other joint branch, which flings the spoon on the way)
        yaw += np.degrees(np.arctan2(RIGHT_SHOULDER[1] - sy, RIGHT_SHOULDER[0] - sx - SPOON_GRASP[0]))
        bx, by = rng.uniform(0.02, 0.08), rng.uniform(0.60, 0.68)
        up = np.array([1.0, 0, 0, 0])
        poses = {
            "holder_joint": np.r_[hx, hy, 0.0, up],
            "tube_joint": np.r_[hx, hy, 0.006 + TUBE_LEN / 2 + 0.0015, up],
            "spoon_joint": np.r_[sx, sy, DISH_FLOOR, turn_about_z(yaw)],
            "bowl_joint": np.r_[bx, by, 0.0, up],
        }
        for i, g in enumerate(settled_granules(seed)):
            poses[f"granule_{i}_joint"] = g + np.array([bx, by, 0.0])
        return poses

    def progress(self, physics: Any) -> Progress:
        return PowderProgress(self, physics)

    def plan(
        self,
        poses: dict[str, np.ndarray],
        start: dict[str, Pose],
        looks: dict[int, dict[str, np.ndarray]],
        approach: dict[str, np.ndarray],
    ) -> dict[str, list[Waypoint]]:
        (l0, lq0), (r0, rq0) = start["left"], start["right"]
        tube0, spoon0 = _pose(poses["tube_joint"]), _pose(poses["spoon_joint"])
        bowl = poses["bowl_joint"][:3]
        grasp_l, grasp_r = _tube_grasp(tube0), _spoon_grasp(spoon0)
        lift_l, lift_r = grasp_l[0] + v(0, 0, 0.07), grasp_r[0] + v(0, 0, 0.06)
        # the objects in the hands (hand -> object): as planned, or as seen at the first check; the
        # hands' tracking error there (planned minus seen grasp point) is added to what follows
        first = looks.get(CHECKS[0])
        in_l, in_r = _compose(_inverse(grasp_l), tube0), _compose(_inverse(grasp_r), spoon0)
        lag_l = lag_r = np.zeros(3)
        if first is not None:
            in_l, in_r = _held(first, "left", "tube_joint", in_l), _held(first, "right", "spoon_joint", in_r)
            lag_l, lag_r = lift_l - first["left"][:3], lift_r - first["right"][:3]

        def hand_r(
            t: int, tip: np.ndarray, tilt: float, held: Pose = in_r, lag: np.ndarray = lag_r
        ) -> Waypoint:
            p, q = _compose(_spoon_at(tip, tilt), _inverse(held))
            return wp(t, p + lag, q, 0.0)

        # the tube upright at the hold point, its mouth where the planned grasp puts it
        tube_q = np.array([1.0, 0, 0, 0])
        if first is not None:
            z_seen = rotate(first["tube_joint"][3:], v(0, 0, 1))
            tube_q = quat_mul(rotation_between(z_seen, v(0, 0, 1)), first["tube_joint"][3:])
        mouth = HOLD + v(0, 0, TUBE_GRASP_BELOW_MOUTH)
        hold_l = _compose((mouth - rotate(tube_q, v(0, 0, TUBE_LEN / 2)), tube_q), _inverse(in_l))

        def aimed(t: int, base: str, offset: np.ndarray, tilt: float) -> Waypoint:
            """The right hand's waypoint at step ``t`` putting the spoon's tip at ``offset`` from
            the bowl or the tube's mouth (``base``), from the looks before ``t``: the mouth and the
            spoon in the hand as last seen, and the hand's tracking error there."""
            seen = [c for c in CHECKS[1:] if c < t and c in looks]
            mouth_t, held, lag = mouth, in_r, lag_r
            if seen:
                c = seen[-1]
                planned = np.asarray(aimed(*next(w for w in path if w[0] == c)).xyz)
                mouth_t = _mouth(_pose(looks[c]["tube_joint"]))
                held, lag = _held(looks[c], "right", "spoon_joint", in_r), planned - looks[c]["right"][:3]
            return hand_r(t, (bowl if base == "bowl" else mouth_t) + offset, tilt, held, lag)

        path = _spoon_path()
        left = [
            wp(0, l0, lq0, 0.0),
            wp(85, grasp_l[0] + v(0, 0, 0.10) + approach["left"], _Q_LEFT, 1.0),  # above the tube (noisy)
            wp(100, grasp_l[0] + v(0, 0, 0.10), _Q_LEFT, 1.0),  # corrected: right above it
            wp(140, grasp_l[0], _Q_LEFT, 1.0),  # straight down: fingers around it
            wp(158, grasp_l[0], _Q_LEFT, 0.0),  # grasp
            wp(185, lift_l, _Q_LEFT, 0.0),  # out of the holder
            wp(CHECKS[0], lift_l, _Q_LEFT, 0.0),
            wp(250, hold_l[0] + lag_l, hold_l[1], 0.0),  # upright at the hold point
            wp(EPISODE_LEN, hold_l[0] + lag_l, hold_l[1], 0.0),
        ]
        right = [
            wp(0, r0, rq0, 0.0),
            wp(85, grasp_r[0] + v(0, 0, 0.09) + approach["right"], grasp_r[1], 1.0),  # above the handle
            wp(100, grasp_r[0] + v(0, 0, 0.09), grasp_r[1], 1.0),  # corrected
            wp(140, grasp_r[0], grasp_r[1], 1.0),  # straight down
            wp(158, grasp_r[0], grasp_r[1], 0.0),  # grasp
            wp(185, lift_r, grasp_r[1], 0.0),  # lift
            wp(CHECKS[0], lift_r, grasp_r[1], 0.0),
            *(aimed(*w) for w in path),  # scoop, carry, aim, pour, back off
        ]
        return {"left": left, "right": right}


def _held(look: dict[str, np.ndarray], side: str, joint: str, planned: Pose) -> Pose:
    """The pose of the object ``joint`` in the frame of ``side``'s grasp point, as seen; ``planned``
    if the hand has lost it (the plan goes on as if it held it, instead of chasing a dropped object)."""
    held = _compose(_inverse(_pose(look[side])), _pose(look[joint]))
    # the object's distance from the grasp point, not its offset, which turns with the hand
    return held if abs(np.linalg.norm(held[0]) - np.linalg.norm(planned[0])) < 0.03 else planned


TASK = PowderTransfer()
