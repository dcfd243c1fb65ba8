"""The experiment's tables in the paper's shape, from the finished cells' records.

- **methods x tasks** (the paper's Table I): every method trained and evaluated with the main prompt
  (the playback row replays a demonstration), with an average column;
- **training prompt x tasks** (Table II): the prompt-study method on the study's tasks, evaluated with
  its training prompt;
- **training prompt x evaluation prompt**: the same policies under every evaluation prompt, pooled
  over the study's tasks;
- **multi-task**: each multi-task policy per task, beside the method's single-task policies.

A table entry pools its cells' episodes over the seeds (and the tasks, in the average column and the
cross-prompt matrix): successes / episodes with the Wilson 95% interval of that pool.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from tvfdit.eval.metrics import wilson_interval
from tvfdit.experiment.spec import ExperimentSpec

Record = dict[str, Any]


def pool(records: Iterable[Record]) -> dict[str, Any] | None:
    """Successes, episodes, rate and Wilson 95% interval of ``records`` together (None: no records)."""
    records = list(records)
    if not records:
        return None
    s, n = sum(r["successes"] for r in records), sum(r["episodes"] for r in records)
    lo, hi = wilson_interval(s, n)
    return {"successes": s, "episodes": n, "rate": s / n, "wilson95": [lo, hi], "cells": len(records)}


def _grid(
    records: list[Record],
    rows: list[str],
    cols: list[str],
    select: Callable[[Record, str, str], bool],
    average: bool,
) -> dict[str, dict[str, Any]]:
    table: dict[str, dict[str, Any]] = {}
    for row in rows:
        table[row] = {col: pool(r for r in records if select(r, row, col)) for col in cols}
        if average:
            table[row]["average"] = pool(r for r in records for col in cols if select(r, row, col))
    return table


def build_tables(spec: ExperimentSpec, records: list[Record]) -> dict[str, Any]:
    """All tables (JSON-able): ``methods``, ``prompts``, ``cross_prompt``, ``multitask`` (those the
    spec asks for)."""
    tasks = list(spec.tasks)
    single = [r for r in records if r["multitask"] is None]
    main = spec.main_prompt

    def method_cell(r: Record, method: str, task: str) -> bool:
        if r["method"] != method or r["task"] != task:
            return False
        return r["kind"] == "playback" or (r["train_prompt"] == main and r["eval_prompt"] == main)

    out: dict[str, Any] = {
        "methods": {
            "rows": [m.name for m in spec.methods],
            "columns": [*tasks, "average"],
            "prompt": main,
            "table": _grid(single, [m.name for m in spec.methods], tasks, method_cell, True),
        }
    }
    study = spec.prompt_study
    if study is not None:
        mine = [r for r in single if r["method"] == study.method and r["task"] in study.tasks]
        out["prompts"] = {
            "method": study.method,
            "rows": list(study.train_prompts),
            "columns": [*study.tasks, "average"],
            "table": _grid(
                mine,
                list(study.train_prompts),
                list(study.tasks),
                lambda r, tp, task: r["train_prompt"] == tp and r["eval_prompt"] == tp and r["task"] == task,
                True,
            ),
        }
        out["cross_prompt"] = {
            "method": study.method,
            "rows": list(study.train_prompts),
            "columns": list(study.eval_prompts),
            "table": _grid(
                mine,
                list(study.train_prompts),
                list(study.eval_prompts),
                lambda r, tp, ep: r["train_prompt"] == tp and r["eval_prompt"] == ep,
                False,
            ),
        }
    if spec.multitask:
        out["multitask"] = []
        for mt in spec.multitask:
            rows = [mt.name, f"{mt.method} (one policy per task)"]

            def pick(r: Record, row: str, task: str, mt: Any = mt, rows: list[str] = rows) -> bool:
                if r["task"] != task or r["method"] != mt.method or r["train_prompt"] != mt.prompt:
                    return False
                if r["eval_prompt"] != mt.prompt:
                    return False
                return r["multitask"] == mt.name if row == rows[0] else r["multitask"] is None

            out["multitask"].append(
                {
                    "name": mt.name,
                    "prompt": mt.prompt,
                    "rows": rows,
                    "columns": [*mt.tasks, "average"],
                    "table": _grid(records, rows, list(mt.tasks), pick, True),
                }
            )
    return out


def _fmt(entry: dict[str, Any] | None) -> str:
    if entry is None:
        return "-"
    lo, hi = entry["wilson95"]
    return f"{entry['successes']}/{entry['episodes']} = {entry['rate']:.0%} ({lo:.0%}-{hi:.0%})"


def _markdown_table(first: str, t: dict[str, Any]) -> list[str]:
    cols = t["columns"]
    lines = [f"| {first} | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for row in t["rows"]:
        lines.append(f"| {row} | " + " | ".join(_fmt(t["table"][row].get(c)) for c in cols) + " |")
    return lines


def render_tables(
    spec: ExperimentSpec, tables: dict[str, Any], records: list[Record], header: list[str]
) -> str:
    """``tables.md``: the tables, then every cell's stage histogram and failure causes."""
    lines = [f"# Experiment: {spec.name}", "", *header, ""]
    lines += ["Each entry: successes / episodes = rate (Wilson 95% interval), pooled over the seeds.", ""]
    t = tables["methods"]
    lines += [f"## Methods x tasks (training and evaluation prompt: {t['prompt']})", ""]
    lines += [*_markdown_table("method", t), ""]
    if "prompts" in tables:
        t = tables["prompts"]
        lines += [f"## Training prompt x tasks ({t['method']}, evaluated with its training prompt)", ""]
        lines += [*_markdown_table("training prompt", t), ""]
        t = tables["cross_prompt"]
        lines += [
            f"## Training prompt x evaluation prompt ({t['method']}, pooled over the study's tasks)",
            "",
        ]
        lines += [*_markdown_table("trained \\ evaluated", t), ""]
    for t in tables.get("multitask", []):
        lines += [f"## Multi-task: {t['name']} (prompt: {t['prompt']})", ""]
        lines += [*_markdown_table("policy", t), ""]
    lines += ["## Cells", "", "| cell | encoders | success | top reward stages | failure causes |",
              "|---|---|---|---|---|"]  # fmt: skip
    for r in records:
        names = r.get("stage_names", {})
        stages = ", ".join(f"{k} {names.get(k, '')}: {v}" for k, v in r["reward_stages"].items() if v)
        causes = "; ".join(f"{c}: {n}" for c, n in r.get("failure_causes", {}).items())
        lines.append(
            f"| {r['cell']} | {_encoders(r)} | {r['successes']}/{r['episodes']} | {stages} | {causes} |"
        )
    return "\n".join(lines) + "\n"


def _encoders(r: Record) -> str:
    """A cell's encoder weights: which towers are pretrained and which random (- for playback)."""
    if not r.get("encoder_weights"):
        return "-"
    towers = [*(f"{t} pretrained" for t in r.get("pretrained_towers", [])),
              *(f"{t} random" for t in r.get("random_towers", []))]  # fmt: skip
    return f"{r['encoder_weights']}: {', '.join(towers)}" if towers else r["encoder_weights"]


def plot_tables(tables: dict[str, Any], path: Path) -> Path:
    """A bar chart per table (methods, training prompts) with the Wilson intervals as error bars."""
    from tvfdit.eval.plots import pyplot

    plt = pyplot()
    panels = [(k, tables[k]) for k in ("methods", "prompts") if k in tables]
    fig, axes = plt.subplots(1, len(panels), figsize=(6.5 * len(panels), 4.2), squeeze=False)
    for ax, (key, t) in zip(axes[0], panels):
        cols, rows = t["columns"], t["rows"]
        width = 0.8 / max(len(rows), 1)
        for i, row in enumerate(rows):
            xs, ys, err_lo, err_hi = [], [], [], []
            for j, col in enumerate(cols):
                e = t["table"][row].get(col)
                if e is None:
                    continue
                xs.append(j + (i - (len(rows) - 1) / 2) * width)
                ys.append(100 * e["rate"])
                err_lo.append(100 * (e["rate"] - e["wilson95"][0]))
                err_hi.append(100 * (e["wilson95"][1] - e["rate"]))
            ax.bar(xs, ys, width, yerr=[err_lo, err_hi], capsize=3, label=row)
        ax.set_xticks(range(len(cols)), cols, rotation=15)
        ax.set_ylim(0, 105)
        ax.set_ylabel("success rate (%)")
        ax.set_title("methods x tasks" if key == "methods" else f"training prompt ({t['method']})")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
