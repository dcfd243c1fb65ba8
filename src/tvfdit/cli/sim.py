"""``tvfdit sim record``: scripted demonstrations in the ALOHA MuJoCo scenes, as a LeRobotDataset v3
(:mod:`tvfdit.sim.record`).

Heavy imports (MuJoCo, dm_control) happen inside the command function.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from tvfdit.sim.names import TASKS as _TASKS


def register(sub: argparse._SubParsersAction) -> None:
    sim = sub.add_parser("sim", help="simulated ALOHA scenes: record scripted demonstrations")
    sim_sub = sim.add_subparsers(dest="sim_command", metavar="SIM_COMMAND", required=True)
    rec = sim_sub.add_parser(
        "record", help="record successful scripted-expert episodes as a LeRobotDataset v3"
    )
    rec.add_argument("--task", choices=_TASKS, required=True)
    rec.add_argument("--episodes", type=int, required=True, help="successful episodes to keep")
    rec.add_argument("--out", type=Path, required=True, help="dataset directory")
    rec.add_argument("--seed", type=int, default=0, help="first seed (seeds fix the object poses)")
    rec.add_argument("--image-size", type=int, default=224, help="square camera images, px")
    rec.add_argument("--max-attempts", type=int, default=None, help="seeds tried at most (default 3N + 10)")
    rec.add_argument(
        "--resume", action="store_true", help="continue an interrupted recording of the same settings"
    )
    rec.add_argument("--overwrite", action="store_true", help="replace an existing dataset / staging folder")
    rec.add_argument("--keep-staging", action="store_true", help="keep <out>.staging/ after writing")
    rec.add_argument("--approach-noise", type=float, default=0.0,
                     help="metres: the expert first goes to a point up to this far off above the object, "
                          "then corrects (demonstrations that show recovery); default 0")  # fmt: skip
    rec.add_argument("--fovy", default=None, metavar="CAMERA=DEGREES[,...]",
                     help="vertical field of view of cameras, replacing the scene's (e.g. top=45); "
                          "stored in the dataset, and evaluation of a policy trained on it uses the same")  # fmt: skip
    rec.add_argument("--visual-mesh-mm", type=float, default=None, metavar="MM",
                     help="draw the arms with their mesh vertices merged on this grid (default 2; 0: the "
                          "scene's own meshes, ~1.8x slower to render; the physics is the same)")  # fmt: skip
    rec.add_argument("--workers", type=int, default=1,
                     help="seeds recorded at once, one process each (up to the CPU cores)")  # fmt: skip
    rec.set_defaults(func=record_command)


def record_command(args: argparse.Namespace) -> int:
    from tvfdit.config import ConfigError
    from tvfdit.sim.aloha import parse_fovy
    from tvfdit.sim.record import RecordConfig, record_dataset

    try:
        config = RecordConfig(
            task=args.task,
            episodes=args.episodes,
            out=args.out,
            seed=args.seed,
            image_size=args.image_size,
            max_attempts=args.max_attempts,
            approach_noise=args.approach_noise,
            fovy=parse_fovy(args.fovy),
            **({} if args.visual_mesh_mm is None else {"visual_mesh_mm": args.visual_mesh_mm}),
        )
    except ValueError as err:
        raise ConfigError(str(err)) from err
    try:
        result = record_dataset(
            config, resume=args.resume, overwrite=args.overwrite, keep_staging=args.keep_staging,
            workers=args.workers,
        )  # fmt: skip
    except (FileExistsError, ValueError, RuntimeError) as err:
        raise ConfigError(str(err)) from err
    except KeyboardInterrupt:
        print(f"\ninterrupted; finished episodes are kept in {config.staging} (continue with --resume)")
        return 130
    n = len(result.kept_seeds) + len(result.failed_seeds)
    print(
        f"wrote {len(result.kept_seeds)} episodes of {config.task} to {config.out} "
        f"(expert success {len(result.kept_seeds)}/{n} seeds; prompts in meta/prompts.json)"
    )
    return 0
