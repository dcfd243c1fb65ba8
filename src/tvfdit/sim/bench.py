"""Simulation step + camera rendering time, and the scripted experts' success rate.

Step timing: ``AlohaSim.act`` (one 20 ms control step: 10 physics steps and the task's reward)
followed by ``observe`` (rendering every configured camera), holding the start pose.
Expert success (``--expert-seeds N``): seeds 0..N-1 of each task, planned on the mocap scene with
the demo's approach noise and replayed in the joint scene without cameras; success = the task's top
reward stage in the replay.
``tvfdit bench sim`` prints both.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np


def _pct(x: list[float]) -> dict[str, float]:
    a = np.asarray(x)
    return {"mean": float(a.mean()), "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99))}


def _timed(sim: Any, actions: Any) -> tuple[list[float], list[float]]:
    """Per-step milliseconds of ``sim.act`` and of the ``sim.observe`` after it, for each action."""
    step_ms, render_ms = [], []
    for a in actions:
        t0 = time.perf_counter()
        sim.act(a)
        t1 = time.perf_counter()
        sim.observe()
        t2 = time.perf_counter()
        step_ms.append(1e3 * (t1 - t0))
        render_ms.append(1e3 * (t2 - t1))
    return step_ms, render_ms


def _timings(step_ms: list[float], render_ms: list[float]) -> dict[str, Any]:
    return {
        "steps": len(step_ms),
        "step_ms": _pct(step_ms),
        "render_ms": _pct(render_ms),
        "total_ms": _pct([a + b for a, b in zip(step_ms, render_ms)]),
    }


def bench_step(
    task: str,
    steps: int,
    image_size: int,
    threads: int | None = None,
    visual_mesh_mm: float | None = None,
    along_expert: bool = False,
    approach_noise: float = 0.05,
) -> dict[str, Any]:
    """Step + render time holding the start pose for ``steps`` steps (after 10 of warm-up); with
    ``along_expert``, also along the whole of the scripted expert's episode of seed 0 (the objects
    grasped and moving, a lab task's granules scooped and poured): the start pose is the cheapest
    state of a scene whose resting objects sleep."""
    from tvfdit.sim.aloha import AlohaSim, SimConfig
    from tvfdit.sim.meshes import drawn_faces

    mesh = {} if visual_mesh_mm is None else {"visual_mesh_mm": visual_mesh_mm}
    sim = AlohaSim(
        SimConfig(task, image_size=(image_size, image_size), render_threads=threads, **mesh), seed=0
    )
    home = np.asarray(sim.description.home, dtype=np.float32)
    step_ms, render_ms = _timed(sim, [home] * (steps + 10))
    out = {
        "task": task,
        "cameras": list(sim.config.cameras),
        "image_size": image_size,
        "render_threads": sim.render_threads,
        "visual_mesh_mm": sim.config.visual_mesh_mm,
        "drawn_triangles": drawn_faces(sim.physics.model.ptr),
        **_timings(step_ms[10:], render_ms[10:]),  # after the warm-up
    }
    if along_expert:
        from tvfdit.sim.expert import ScriptedExpert

        actions, _ = ScriptedExpert(task, approach_noise).joint_trajectory(0)
        sim.reset(0)
        out["along_expert"] = {
            "seed": 0,
            "approach_noise": approach_noise,
            **_timings(*_timed(sim, actions)),
            "reward": int(sim.max_reward),  # the top stage the episode reached, as printed
        }
    sim.close()
    return out


def bench_experts(n: int, tasks: list[str] | tuple[str, ...], approach_noise: float = 0.0) -> dict[str, Any]:
    """Seeds 0..n-1 of each of ``tasks``: successes in the joint replay and in the mocap scene, the
    best stage of each replay and the stage histogram."""
    from tvfdit.sim import scenes
    from tvfdit.sim.aloha import AlohaSim, SimConfig
    from tvfdit.sim.expert import ScriptedExpert

    out = {}
    for task in tasks:
        t0 = time.perf_counter()
        spec = scenes.task_spec(task)
        expert, sim = ScriptedExpert(task, approach_noise), AlohaSim(SimConfig(task=task, cameras=()))
        mocap, replay = [], []
        for seed in range(n):
            ep = expert.episode(seed, sim)
            mocap.append(ep.mocap_max_reward)
            replay.append(ep.max_reward)
        sim.close()
        out[task] = {
            "seeds": n,
            "approach_noise": approach_noise,
            "success": sum(r == spec.max_reward for r in replay),
            "mocap_success": sum(r == spec.max_reward for r in mocap),
            "replay_max_reward": replay,
            "stages": {f"{s}: {spec.stage_name(s)}": replay.count(s) for s in range(spec.max_reward + 1)},
            "seconds": time.perf_counter() - t0,
        }
    return out
