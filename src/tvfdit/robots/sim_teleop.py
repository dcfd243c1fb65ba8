"""The recorder in simulation: the ALOHA sim as the followers, a scripted "leader".

The leader is the task's :class:`tvfdit.sim.expert.ScriptedExpert` joint trajectory for the episode's
seed (planned on the mocap scene, as ``tvfdit sim record`` does); the followers are the joint scene
(:class:`tvfdit.sim.aloha.AlohaSim`), which ``teleop_step`` commands to the leader's joints each tick,
as the CobotMagic's followers are commanded to its leaders'. Past the trajectory's end the leader
holds its last pose. ``tvfdit record --robot sim --task transfer_cube`` records with it.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from tvfdit.sim.aloha import CAMERAS


class SimTeleop:
    """A :class:`tvfdit.robots.recorder.TeleopSource` over the simulator (square images of
    ``image_size`` px). :attr:`episode_ticks` is the task's scripted episode length; :attr:`success`
    whether the followers reached the task's top reward stage in this episode."""

    def __init__(
        self,
        task: str,
        image_size: int = 224,
        cameras: tuple[str, ...] = CAMERAS,
        approach_noise: float = 0.0,
    ) -> None:
        from tvfdit.sim.aloha import AlohaSim, SimConfig
        from tvfdit.sim.expert import ScriptedExpert

        self.task = task
        self.sim = AlohaSim(SimConfig(task=task, cameras=tuple(cameras), image_size=(image_size, image_size)))
        self.expert = ScriptedExpert(task, approach_noise)
        self.description = self.sim.description
        self.episode_ticks = self.sim.config.episode_len
        self.leader: np.ndarray | None = None  # (N, 14) the scripted leader's joints
        self._t = 0

    def reset(self, seed: int | None = None) -> None:
        seed = 0 if seed is None else int(seed)
        self.leader, _ = self.expert.joint_trajectory(seed)  # (N, 14)
        self.sim.reset(seed)
        self._t = 0

    def observe(self) -> dict[str, Any]:
        return self.sim.observe()

    def leader_action(self) -> np.ndarray:
        """The leader's joints now (14,): its trajectory's current step (the start pose before a reset)."""
        if self.leader is None:
            return self.sim.qpos.astype(np.float32)
        return self.leader[min(self._t, len(self.leader) - 1)].copy()

    def teleop_step(self) -> np.ndarray:
        action = self.leader_action()
        self.sim.act(action)
        if self.leader is not None:
            self._t += 1
        return action

    @property
    def success(self) -> bool:
        return self.sim.success

    def stop(self) -> None:
        self.sim.stop()

    def close(self) -> None:
        self.sim.close()
