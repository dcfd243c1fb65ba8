"""``tvfdit experiment SPEC.toml --out DIR``: run an experiment grid (:mod:`tvfdit.experiment`)."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "experiment",
        help="run the paper's experiments (or your own) from a spec file: tables.md, results.json, a chart",
        description="Records or reuses each task's demonstrations, builds or reuses the feature caches, trains "
        "and evaluates every cell of the spec's grid, and writes tables in the paper's shape. Resumable: "
        "rerun the same command and only unfinished cells run. A method with weights = \"sim\" first builds "
        "the encoders pretrained on the simulator (tvfdit pretrain), once per ViT. Specs: "
        "experiments/paper.toml, experiments/cpu-smoke.toml, experiments/cpu-lab.toml.",
    )
    p.add_argument("spec", type=Path, help="experiment spec (TOML)")
    p.add_argument(
        "--out", type=Path, required=True, help="experiment folder (data, runs, evaluations, tables)"
    )
    p.add_argument(
        "--list", action="store_true", help="list the grid's cells and which are done; run nothing"
    )
    p.add_argument("--tables", action="store_true",
                   help="write tables.md, results.json and the chart from the cells finished so far; run "
                        "nothing (while a run goes on, or after one was stopped)")  # fmt: skip
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tvfdit.experiment import load_spec, run_experiment

    spec = load_spec(args.spec)
    if args.list:
        from tvfdit.experiment.runner import ExperimentRunner

        runner = ExperimentRunner(spec, args.out)
        for cell in runner.cells:
            print(f"{'done' if runner.done(cell) else 'todo'}  {cell.slug}")
        return 0
    if args.tables:
        from tvfdit.experiment import write_outputs
        from tvfdit.experiment.runner import ExperimentRunner

        runner = ExperimentRunner(spec, args.out)
        write_outputs(spec, args.out, runner.records(), 0.0, total_cells=len(runner.cells))
        print(
            f"{len(runner.records())} of {len(runner.cells)} cells done; tables in {args.out / 'tables.md'}"
        )
        return 0
    run_experiment(spec, args.out, progress=not args.no_progress)
    return 0
