"""The paper's Fig. 6 disturbance on tube_cleaning: the tube the left hand holds turns in its grip."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("gym_aloha")

from tvfdit.sim.aloha import AlohaSim, SimConfig
from tvfdit.sim.expert import ScriptedExpert

pytestmark = pytest.mark.slow


def _axis(quat: np.ndarray) -> np.ndarray:
    import mujoco

    r = np.empty(9)
    mujoco.mju_quat2Mat(r, quat)
    return r.reshape(3, 3)[:, 2]  # the tube's axis (z: out of its mouth)


def test_the_held_tube_turns_in_the_left_hands_grip_and_stays_held():
    expert = ScriptedExpert("tube_cleaning")
    actions, _ = expert.joint_trajectory(3)
    with AlohaSim(SimConfig("tube_cleaning", cameras=()), seed=3) as sim:
        for a in actions[:250]:  # the left hand has lifted the tube out of the rack and holds it
            sim.act(a)
        assert sim.max_reward >= 1
        before = sim.object_pose("tube_joint")
        pivot, closing = sim.grasp_points()["left"]
        assert sim.rotate_object("tube_joint", 20.0) == "left hand"
        after = sim.object_pose("tube_joint")
        # turned by 20 degrees about the fingers' closing axis (across the tube), through the point between them
        cos = float(np.dot(_axis(before[3:]), _axis(after[3:])))
        assert np.rad2deg(np.arccos(np.clip(cos, -1, 1))) == pytest.approx(20.0, abs=1e-3)
        assert np.linalg.norm(after[:3] - pivot) == pytest.approx(
            np.linalg.norm(before[:3] - pivot), abs=1e-9
        )
        assert (
            abs(np.dot(after[:3] - before[:3], closing)) < 1e-9
        )  # the turn moves the centre across the axis
        for a in actions[250:300]:  # the arm goes on; the tube stays in the hand, the physics sound
            sim.act(a)
        held = sim.object_pose("tube_joint")
        assert np.isfinite(held).all() and np.linalg.norm(held[:3] - sim.grasp_points()["left"][0]) < 0.1
        assert int(sim.physics.data.warning.number.sum()) == 0


def test_a_free_object_turns_about_the_vertical():
    with AlohaSim(SimConfig("tube_cleaning", cameras=()), seed=3) as sim:
        before = sim.object_pose("brush_joint")
        assert sim.rotate_object("brush_joint", 90.0) == "vertical"
        after = sim.object_pose("brush_joint")
    np.testing.assert_allclose(after[:3], before[:3], atol=1e-12)
