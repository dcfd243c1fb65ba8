"""tvfdit experiment end to end: a 2-cell grid with the tiny preset, then a resume that skips both."""

from __future__ import annotations

import json

import pytest

pytest.importorskip("gym_aloha")

from tvfdit.experiment import run_experiment
from tvfdit.experiment.runner import ExperimentRunner
from tvfdit.experiment.spec import parse_spec

pytestmark = pytest.mark.slow

SPEC = {
    "experiment": {
        "name": "two-cells", "device": "cpu", "tasks": ["transfer_cube"], "seeds": [0], "demonstrations": 2,
        "steps": 2, "batch_size": 4, "eval_episodes": 1, "eval_max_steps": 8, "compile": False,
    },
    "method": [{"name": "TVF-DiT tiny", "preset": "tiny"}],
    "prompt_study": {"method": "TVF-DiT tiny", "train_prompts": ["detailed"], "eval_prompts": ["concise"]},
}  # fmt: skip


def _toml(spec: dict) -> str:
    """The spec as TOML text (strings, numbers, booleans and lists of them are all it holds)."""
    lines = []
    for table, body in spec.items():
        for entry in body if isinstance(body, list) else [body]:
            lines.append(f"[[{table}]]" if isinstance(body, list) else f"[{table}]")
            lines += [f"{k} = {json.dumps(v)}" for k, v in entry.items()]
    return "\n".join(lines) + "\n"


def test_a_two_cell_grid_runs_writes_tables_and_resumes(tmp_path, monkeypatch):
    spec = parse_spec(SPEC, "two-cells.toml")
    out = tmp_path / "exp"
    results = run_experiment(spec, out, log=lambda _: None, progress=False)
    cells = results["cells"]
    assert [(c["train_prompt"], c["eval_prompt"]) for c in cells] == [
        ("detailed", "detailed"),
        ("detailed", "concise"),
    ]
    for c in cells:
        assert c["method"] == "TVF-DiT tiny" and c["task"] == "transfer_cube" and c["episodes"] == 1
        assert 0.0 <= c["wilson95"][0] <= c["success_rate"] <= c["wilson95"][1] <= 1.0
        assert sum(c["reward_stages"].values()) == 1 and c["stage_names"]["4"] == "handed over"
        assert (out / c["report"]).is_file()
    # one policy trained, evaluated under both prompts; each episode got the prompt of its cell
    assert len(list((out / "train").iterdir())) == 1
    reports = [json.loads((out / c["report"]).with_suffix(".json").read_text()) for c in cells]
    from tvfdit.sim import prompt_variants

    variants = prompt_variants("transfer_cube")
    assert [r["per_episode"][0]["prompt"] for r in reports] == [variants["detailed"], variants["concise"]]
    md = (out / "tables.md").read_text()
    assert "## Methods x tasks" in md and "## Training prompt x evaluation prompt" in md
    assert (out / "success.png").read_bytes()[:4] == b"\x89PNG"
    assert json.loads((out / "results.json").read_text())["cells_done"] == 2
    # the tables can be rewritten from the finished cells without running anything
    from tvfdit.cli.app import main

    (out / "tables.md").unlink()
    spec_file = tmp_path / "two-cells.toml"
    spec_file.write_text(_toml(SPEC))
    assert main(["experiment", str(spec_file), "--out", str(out), "--tables"]) == 0
    assert "## Methods x tasks" in (out / "tables.md").read_text()

    # a rerun finds both cells done and runs nothing
    def refuse(*_):
        raise AssertionError("a finished cell ran again")

    monkeypatch.setattr(ExperimentRunner, "_evaluate", refuse)
    assert run_experiment(spec, out, log=lambda _: None, progress=False)["cells_done"] == 2

    # a cell whose result is gone (killed before it finished) is the only one that runs
    ran = []
    monkeypatch.setattr(ExperimentRunner, "_evaluate", lambda self, cell: ran.append(cell.slug) or reports[1])
    (out / cells[1]["report"]).parent.joinpath("result.json").unlink()
    run_experiment(spec, out, log=lambda _: None, progress=False)
    assert ran == [cells[1]["cell"]]
