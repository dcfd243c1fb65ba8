"""``tvfdit bench sim``: simulation step + camera rendering time, and the scripted experts' success rate
(:mod:`tvfdit.sim.bench`)."""

from __future__ import annotations

import argparse
import json

from tvfdit.sim.names import TASKS


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sim", help="ALOHA sim: step + render time; scripted-expert success rate")
    p.add_argument("--task", action="append", choices=(*TASKS, "all"), default=None,
                   help="task to time (and to run the expert of), repeatable; all: every task "
                        "(default transfer_cube)")  # fmt: skip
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
    p.add_argument("--along-expert", action="store_true",
                   help="also time step + render along the expert's episode of seed 0 (objects moving), "
                        "not only holding the start pose")  # fmt: skip
    p.add_argument("--expert-seeds", type=int, default=0, help="also run the tasks' experts on seeds 0..N-1")
    p.add_argument("--approach-noise", type=float, default=0.05, metavar="M",
                   help="the experts' approach noise in metres, as the demo records (default 0.05)")  # fmt: skip
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tvfdit.sim.bench import bench_experts, bench_step

    tasks = list(TASKS) if "all" in (args.task or ()) else list(dict.fromkeys(args.task or ["transfer_cube"]))
    options = {"along_expert": args.along_expert, "approach_noise": args.approach_noise}
    steps = {
        t: bench_step(t, args.steps, args.image_size, args.render_threads, args.visual_mesh_mm, **options)
        for t in tasks
    }
    experts = bench_experts(args.expert_seeds, tasks, args.approach_noise) if args.expert_seeds > 0 else None
    if args.json:
        print(json.dumps({"step": steps, "experts": experts}))
        return 0
    fmt = lambda d: f"mean {d['mean']:6.2f}   p50 {d['p50']:6.2f}   p99 {d['p99']:6.2f} ms"  # noqa: E731
    for step in steps.values():
        print(
            f"sim {step['task']}: {len(step['cameras'])} cameras at {step['image_size']} px, {step['steps']} steps, "
            f"{step['render_threads'] or 'no'} drawing threads, {step['drawn_triangles']} triangles drawn "
            f"(meshes on a {step['visual_mesh_mm']:g} mm grid)"
        )
        print(f"  step (physics + reward)   {fmt(step['step_ms'])}")
        print(f"  render (all cameras)      {fmt(step['render_ms'])}")
        print(f"  step + render             {fmt(step['total_ms'])}   (target <= 15 ms)")
        if "along_expert" in step:
            a = step["along_expert"]
            print(
                f"  along the expert's seed-{a['seed']} episode ({a['steps']} steps, top stage {a['reward']}):"
            )
            print(f"    step                    {fmt(a['step_ms'])}")
            print(f"    render                  {fmt(a['render_ms'])}")
            print(f"    step + render           {fmt(a['total_ms'])}")
    for task, r in (experts or {}).items():
        print(
            f"expert {task}: {r['success']}/{r['seeds']} seeds succeed in the joint replay "
            f"({r['mocap_success']}/{r['seeds']} in the mocap scene; approach noise {r['approach_noise']:g} m), "
            f"{r['seconds']:.1f} s"
        )
    return 0
