"""``tvfdit bench sim``: simulation step + camera rendering time, and the scripted experts' success rate.

Step timing: ``AlohaSim.act`` (one 20 ms control step: 10 physics steps and the task's reward)
followed by ``observe`` (rendering every configured camera), holding the start pose.
Expert success (``--expert-seeds N``): seeds 0..N-1 of each task, planned on the mocap scene and
replayed in the joint scene without cameras; success = reward stage 4 in the replay.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import numpy as np


def register_bench(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sim", help="ALOHA sim: step + render time; scripted-expert success rate")
    p.add_argument("--task", choices=("transfer_cube", "insertion"), default="transfer_cube")
    p.add_argument("--steps", type=int, default=200, help="control steps timed")
    p.add_argument("--image-size", type=int, default=224, help="square camera images, px")
    p.add_argument(
        "--render-threads",
        type=int,
        default=None,
        help="drawing threads (default: one per camera on a multi-core machine; 0: the calling thread)",
    )
    p.add_argument(
        "--visual-mesh-mm",
        type=float,
        default=None,
        metavar="MM",
        help="grid of the drawn meshes (default: SimConfig's, 2; 0: the scene's own meshes)",
    )
    p.add_argument(
        "--expert-seeds", type=int, default=0, help="also run the experts on seeds 0..N-1 (both tasks)"
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def _pct(x: list[float]) -> dict[str, float]:
    a = np.asarray(x)
    return {"mean": float(a.mean()), "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99))}


def bench_step(
    task: str, steps: int, image_size: int, threads: int | None = None, visual_mesh_mm: float | None = None
) -> dict[str, Any]:
    from tvfdit.sim.aloha import AlohaSim, SimConfig
    from tvfdit.sim.meshes import drawn_faces

    mesh = {} if visual_mesh_mm is None else {"visual_mesh_mm": visual_mesh_mm}
    sim = AlohaSim(
        SimConfig(task, image_size=(image_size, image_size), render_threads=threads, **mesh), seed=0
    )
    used = sim.render_threads
    home = np.asarray(sim.description.home, dtype=np.float32)
    step_ms, render_ms = [], []
    for i in range(steps + 10):
        t0 = time.perf_counter()
        sim.act(home)
        t1 = time.perf_counter()
        sim.observe()
        t2 = time.perf_counter()
        if i >= 10:  # warm-up
            step_ms.append(1e3 * (t1 - t0))
            render_ms.append(1e3 * (t2 - t1))
    sim.close()
    total = [a + b for a, b in zip(step_ms, render_ms)]
    return {
        "task": task,
        "cameras": list(sim.config.cameras),
        "image_size": image_size,
        "render_threads": used,
        "visual_mesh_mm": sim.config.visual_mesh_mm,
        "drawn_triangles": drawn_faces(sim.physics.model.ptr),
        "steps": steps,
        "step_ms": _pct(step_ms),
        "render_ms": _pct(render_ms),
        "total_ms": _pct(total),
    }


def bench_experts(n: int) -> dict[str, Any]:
    from tvfdit.sim.aloha import AlohaSim, SimConfig
    from tvfdit.sim.expert import ScriptedExpert

    out = {}
    for task in ("transfer_cube", "insertion"):
        t0 = time.perf_counter()
        expert, sim = ScriptedExpert(task), AlohaSim(SimConfig(task=task, cameras=()))
        mocap, replay = [], []
        for seed in range(n):
            ep = expert.episode(seed, sim)
            mocap.append(ep.mocap_max_reward)
            replay.append(ep.max_reward)
        sim.close()
        out[task] = {
            "seeds": n,
            "success": sum(r == 4 for r in replay),
            "mocap_success": sum(r == 4 for r in mocap),
            "replay_max_reward": replay,
            "seconds": time.perf_counter() - t0,
        }
    return out


def run(args: argparse.Namespace) -> int:
    step = bench_step(args.task, args.steps, args.image_size, args.render_threads, args.visual_mesh_mm)
    experts = bench_experts(args.expert_seeds) if args.expert_seeds > 0 else None
    if args.json:
        print(json.dumps({"step": step, "experts": experts}))
        return 0
    fmt = lambda d: f"mean {d['mean']:6.2f}   p50 {d['p50']:6.2f}   p99 {d['p99']:6.2f} ms"  # noqa: E731
    print(
        f"sim {step['task']}: {len(step['cameras'])} cameras at {step['image_size']} px, {step['steps']} steps, "
        f"{step['render_threads'] or 'no'} drawing threads, {step['drawn_triangles']} triangles drawn "
        f"(meshes on a {step['visual_mesh_mm']:g} mm grid)"
    )
    print(f"  step (physics + reward)   {fmt(step['step_ms'])}")
    print(f"  render (all cameras)      {fmt(step['render_ms'])}")
    print(f"  step + render             {fmt(step['total_ms'])}   (target <= 15 ms)")
    for task, r in (experts or {}).items():
        print(
            f"expert {task}: {r['success']}/{r['seeds']} seeds succeed in the joint replay "
            f"({r['mocap_success']}/{r['seeds']} in the mocap scene), {r['seconds']:.1f} s"
        )
    return 0
