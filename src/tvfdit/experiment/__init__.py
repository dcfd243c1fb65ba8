"""``tvfdit experiment``: the paper's experiments (and variants) from one spec file.

:mod:`~tvfdit.experiment.spec` reads and checks the spec, :mod:`~tvfdit.experiment.runner` runs its
grid cell by cell (resumably), :mod:`~tvfdit.experiment.tables` aggregates the finished cells into
the paper's tables and a bar chart. :func:`run_experiment` does all three.
"""

from __future__ import annotations

import platform
from collections.abc import Callable
from pathlib import Path
from typing import Any

from tvfdit.experiment.spec import ExperimentSpec, load_spec, parse_spec, spec_dict

__all__ = ["ExperimentSpec", "load_spec", "parse_spec", "run_experiment", "write_outputs"]


def run_experiment(
    spec: ExperimentSpec, out: str | Path, log: Callable[[str], None] = print, progress: bool = True
) -> dict[str, Any]:
    """Run every unfinished cell of ``spec`` under ``out``, then write ``results.json``,
    ``tables.md`` and ``success.png`` there; the results."""
    import time

    from tvfdit.experiment.runner import ExperimentRunner

    t0 = time.perf_counter()
    runner = ExperimentRunner(spec, out, log=log, progress=progress)
    records = runner.run()
    results = write_outputs(spec, Path(out), records, time.perf_counter() - t0, total_cells=len(runner.cells))
    log(
        f"experiment {spec.name}: tables in {Path(out) / 'tables.md'}, results in {Path(out) / 'results.json'}"
    )
    return results


def write_outputs(
    spec: ExperimentSpec, out: Path, records: list[dict[str, Any]], wall: float, total_cells: int
) -> dict[str, Any]:
    """``results.json``, ``tables.md`` and ``success.png`` from the finished cells' ``records``."""
    import torch

    from tvfdit.experiment.tables import build_tables, plot_tables, render_tables
    from tvfdit.fsio import atomic_write, write_json
    from tvfdit.hardware import cpu_name

    weights = sorted({m.weights or "preset default" for m in spec.methods if not m.playback})
    machine = {
        "platform": platform.platform(),
        "cpu": cpu_name(),
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        "device": spec.device,
    }
    sim_note = (
        " (sim: pretrained here on the simulator's renders by tvfdit pretrain; each cell's pretrained and "
        "random towers are in its row below)"
    )
    tables = build_tables(spec, records)
    results = {
        "spec": spec_dict(spec),
        "machine": machine,
        "wall_seconds_this_run": wall,
        "cells_total": total_cells,
        "cells_done": len(records),
        "cells": records,
        "tables": tables,
    }
    write_json(out / "results.json", results)
    header = [
        f"- spec: `{spec.source}`; {len(records)} of {total_cells} cells done",
        f"- machine: {machine['cpu']}"
        + (f", GPU {machine['cuda']}" if machine["cuda"] else "")
        + f"; device {spec.device}",
        f"- encoder weights: {', '.join(weights)}{sim_note if 'sim' in weights else ''}; {spec.demonstrations} demonstrations per task, "
        f"{spec.steps} training steps, {spec.eval_episodes} evaluation episodes per cell, seeds {list(spec.seeds)}",
        f"- wall time of this run: {wall / 60:.1f} min" if wall else "- tables of the cells finished so far",
        "",
        "![success rates](success.png)",
    ]
    atomic_write(out / "tables.md", render_tables(spec, tables, records, header).encode())
    if records:
        plot_tables(tables, out / "success.png")
    return results
