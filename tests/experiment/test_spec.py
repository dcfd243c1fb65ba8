"""Experiment specs: the shipped ones parse, mistakes name the key and the fix, the grid and tables."""

from __future__ import annotations

from pathlib import Path

import pytest

from tvfdit.config import ConfigError
from tvfdit.experiment.runner import plan_cells
from tvfdit.experiment.spec import load_spec, parse_spec
from tvfdit.experiment.tables import build_tables, pool, render_tables

ROOT = Path(__file__).resolve().parents[2]


def _raw(**experiment):
    return {
        "experiment": {"name": "t", "tasks": ["transfer_cube", "insertion"], **experiment},
        "method": [{"name": "TVF-DiT", "preset": "tiny"}, {"name": "Playback", "playback": True}],
        "prompt_study": {
            "method": "TVF-DiT",
            "train_prompts": ["irrelevant", "detailed"],
            "eval_prompts": ["concise", "detailed"],
        },
        "multitask": [{"name": "both", "method": "TVF-DiT", "tasks": ["transfer_cube", "insertion"]}],
    }


@pytest.mark.parametrize("name", ["paper", "cpu-smoke", "cpu-lab"])
def test_the_shipped_specs_parse(name):
    spec = load_spec(ROOT / "experiments" / f"{name}.toml")
    assert spec.name == name and spec.methods and plan_cells(spec)
    assert any(m.playback for m in spec.methods)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda r: r["experiment"].update(stpes=3), r"unknown key experiment\.stpes.*Did you mean 'steps'"),
        (
            lambda r: r["experiment"].update(steps="many"),
            r"experiment\.steps = 'many' must be a int; write e\.g\. 1",
        ),
        (
            lambda r: r["experiment"].update(tasks=["tube_washing"]),
            r"unknown task 'tube_washing'.*tube_cleaning",
        ),
        (lambda r: r["experiment"].update(device="tpu"), r"experiment\.device = 'tpu'; use one of"),
        (lambda r: r["experiment"].update(main_prompt="vague"), r"main_prompt names prompt variant 'vague'"),
        (
            lambda r: r["method"][0].update(preset="tinyy"),
            r"method\[0\]\.preset = 'tinyy' is unknown.*'tiny'",
        ),
        (lambda r: r["method"][1].update(preset="tiny"), r"sets both playback and preset.*drop preset"),
        (lambda r: r["method"][0].pop("preset"), r"method\[0\]\.preset is missing; add preset ="),
        (
            lambda r: r["prompt_study"].update(method="Playback"),
            r"is not a trained \[\[method\]\].*'TVF-DiT'",
        ),
        (lambda r: r["multitask"][0].update(tasks=["insertion"]), r"must name two or more"),
        (lambda r: r.update(methods=[]), r"unknown table \[methods\].*Did you mean 'method'"),
        (lambda r: r["experiment"].pop("name"), r"experiment\.name is missing; add name ="),
    ],
)
def test_spec_mistakes_name_the_key_and_the_fix(change, message):
    raw = _raw()
    change(raw)
    with pytest.raises(ConfigError, match=message):
        parse_spec(raw, "my.toml")


def test_a_missing_or_broken_file_is_explained(tmp_path):
    with pytest.raises(ConfigError, match="not found; the shipped specs are"):
        load_spec(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[experiment\nname = 1\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_spec(bad)


def test_the_grid_has_every_cell_once():
    spec = parse_spec(_raw(seeds=[0, 1]))
    cells = plan_cells(spec)
    slugs = [c.slug for c in cells]
    assert len(slugs) == len(set(slugs))
    # playback: one per task; TVF-DiT: 2 tasks x 2 training prompts x 2 seeds, each evaluated with its own
    # prompt and the study's (irrelevant: + concise, detailed; detailed: + concise); multi-task: 2 seeds x 2 tasks
    assert sum(c.train is None for c in cells) == 2
    single = [c for c in cells if c.train is not None and c.multitask is None]
    assert len({c.train.slug for c in single}) == 8
    assert len(single) == 2 * 2 * (3 + 2)
    multi = [c for c in cells if c.multitask]
    assert len(multi) == 4 and {c.train.tasks for c in multi} == {("transfer_cube", "insertion")}


def _rec(method, task, s, n, tp="detailed", ep="detailed", kind="policy", multitask=None):
    return {"cell": f"{method}-{task}-{tp}-{ep}", "method": method, "kind": kind, "task": task, "train_prompt": tp,
            "eval_prompt": ep, "successes": s, "episodes": n, "multitask": multitask,
            "reward_stages": {"0": n - s, "4": s}, "stage_names": {"0": "nothing", "4": "done"},
            "failure_causes": {}}  # fmt: skip


def test_tables_pool_cells_as_the_paper_counts():
    spec = parse_spec(_raw())
    records = [
        _rec("TVF-DiT", "transfer_cube", 8, 10),
        _rec("TVF-DiT", "insertion", 9, 10),
        _rec("Playback", "transfer_cube", 0, 10, tp=None, kind="playback"),
        _rec("TVF-DiT", "transfer_cube", 2, 10, tp="irrelevant", ep="irrelevant"),
        _rec("TVF-DiT", "transfer_cube", 5, 10, tp="detailed", ep="concise"),
        _rec("TVF-DiT", "insertion", 7, 10, tp="detailed", ep="concise"),
        _rec("TVF-DiT", "transfer_cube", 6, 10, multitask="both"),
    ]
    t = build_tables(spec, records)
    methods = t["methods"]["table"]
    assert (
        methods["TVF-DiT"]["average"]["successes"] == 17 and methods["TVF-DiT"]["average"]["episodes"] == 20
    )
    assert methods["Playback"]["transfer_cube"]["rate"] == 0.0 and methods["Playback"]["insertion"] is None
    assert pool([records[0]])["wilson95"] == pytest.approx([0.4902, 0.9433], abs=1e-4)  # Wilson of 8/10
    assert t["prompts"]["table"]["irrelevant"]["transfer_cube"]["successes"] == 2
    cross = t["cross_prompt"]["table"]
    assert (
        cross["detailed"]["concise"]["successes"] == 12 and cross["detailed"]["detailed"]["successes"] == 17
    )
    multi = t["multitask"][0]["table"]
    assert multi["both"]["transfer_cube"]["successes"] == 6
    assert multi["TVF-DiT (one policy per task)"]["transfer_cube"]["successes"] == 8
    md = render_tables(spec, t, records, ["- test"])
    assert "| TVF-DiT | 8/10 = 80% (49%-94%) | 9/10 = 90% (60%-98%) | 17/20 = 85% (64%-95%) |" in md
    assert "## Training prompt x evaluation prompt" in md


def _mt(name="both", tasks=("transfer_cube", "insertion")):
    return {"name": name, "method": "TVF-DiT", "tasks": list(tasks)}


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda r: r["experiment"].update(lr=float("nan")), r"experiment\.lr = nan must be a finite number"),
        (lambda r: r["experiment"].update(lr=float("inf")), r"experiment\.lr = inf must be a finite number"),
        (lambda r: r["experiment"].update(lr=-1), r"experiment\.lr = -1\.0 must be > 0"),
        (
            lambda r: r["experiment"].update(approach_noise=float("nan")),
            r"approach_noise = nan must be a finite",
        ),
        (lambda r: r["experiment"].update(approach_noise=-0.5), r"approach_noise = -0\.5 must be >= 0"),
        (lambda r: r["experiment"].update(videos=-3), r"experiment\.videos = -3 must be >= 0"),
        (
            lambda r: r["experiment"].update(eval_seed=-1),
            r"experiment\.eval_seed = -1 must be in \[0, 2\*\*32",
        ),
        (
            lambda r: r["experiment"].update(fovy={"top": -10}),
            r"experiment\.fovy\.top = -10 must be a field of view",
        ),
        (
            lambda r: r["experiment"].update(fovy={"top": float("nan")}),
            r"fovy\.top = nan must be a field of view",
        ),
        (
            lambda r: r["experiment"].update(fovy={"top": "wide"}),
            r"fovy\.top = 'wide' must be a field of view",
        ),
        (
            lambda r: r["experiment"].update(fovy={"topp": 45}),
            r"fovy names camera 'topp'.*Did you mean 'top'",
        ),
        (lambda r: r["method"][1].update(playback_episode=-1), r"playback_episode = -1 is not a recorded"),
        (
            lambda r: r["method"][1].update(playback_episode=999),
            r"playback_episode = 999 is not a recorded demonstration \(the spec records 50",
        ),
        (lambda r: r["method"][0].update(set=[1, 2]), r"method\[0\]\.set has 1, which is not a KEY=VALUE"),
        (lambda r: r["method"][0].update(set=["chunk_sise=4"]), r"method\[0\]\.set: .*no field 'chunk_sise'"),
        (lambda r: r["experiment"].update(seeds=[True]), r"experiment\.seeds = \[True\] must be integers"),
        (lambda r: r["experiment"].update(seeds=[2**64]), r"must be integers in \[0, 2\*\*32\)"),
        (lambda r: r["experiment"].update(seeds=[0, 1, 0]), r"experiment\.seeds = \[0, 1, 0\] names 0 twice"),
        (
            lambda r: r.update(multitask=[_mt(tasks=["insertion", "transfer_cube", "insertion"])]),
            r"multitask\[0\]\.tasks = .* names 'insertion' twice",
        ),
        (lambda r: r.update(multitask=[_mt(), _mt()]), r"multitask\[1\]\.name = 'both' is multitask\[0\]'s"),
        (
            lambda r: r.update(multitask=[_mt(), _mt("again", ["insertion", "transfer_cube"])]),
            r"multitask\[1\] trains what multitask\[0\] \('both'\) trains.*drop the duplicate",
        ),
    ],
)
def test_spec_values_that_would_fail_later_are_refused_at_parse_time(change, message):
    raw = _raw()
    change(raw)
    with pytest.raises(ConfigError, match=message) as err:
        parse_spec(raw, "my.toml")
    assert str(err.value).startswith("my.toml: ") and "\n" not in str(err.value)


def test_every_cell_of_a_valid_grid_has_a_folder_of_its_own():
    raw = _raw(seeds=[0, 3], fovy={"top": 45, "angle": 60.0})
    raw["method"][0]["set"] = ["chunk_size=20"]
    raw["multitask"].append(_mt("concise both", ["insertion", "transfer_cube"]) | {"prompt": "concise"})
    spec = parse_spec(raw)
    assert spec.fovy == (("angle", 60.0), ("top", 45.0))
    slugs = [c.slug for c in plan_cells(spec)]
    assert len(slugs) == len(set(slugs))


LAB = ("tube_cleaning", "tube_arrangement", "powder_transfer")


def test_the_cpu_lab_spec_runs_the_papers_protocol_on_the_lab_tasks():
    spec = load_spec(ROOT / "experiments" / "cpu-lab.toml")
    assert spec.tasks == LAB and spec.device == "cpu" and spec.main_prompt == "detailed"
    presets = {m.name: (m.preset, m.weights) for m in spec.methods if not m.playback}
    assert presets == {
        "TVF-DiT": ("tiny", "sim"),
        "DINOv3 + SmolLM2": ("dinov3-smollm2-tiny", "sim"),
        "SmolVLM2": ("smolvlm2-tiny", "sim"),  # its vision tower pretrained, the rest random
    }
    assert [m.name for m in spec.methods if m.playback] == ["Playback"]
    cells = plan_cells(spec)
    single = [c for c in cells if c.multitask is None]
    # methods x tasks: every method on every lab task, trained and evaluated with the detailed prompt
    main = {(c.method.name, c.task) for c in single if c.task in LAB}
    assert main == {(m.name, t) for m in spec.methods for t in LAB}
    assert all(
        c.eval_prompt == "detailed" and c.train_prompt in (None, "detailed") for c in single if c.task in LAB
    )
    # the prompt study: TVF-DiT on tube_arrangement_hole, training x evaluation prompt over (a), (b), (c)
    hole = [c for c in single if c.task == "tube_arrangement_hole"]
    variants = ("irrelevant", "concise", "detailed")
    assert {c.method.name for c in hole} == {"TVF-DiT"}
    assert sorted((c.train_prompt, c.eval_prompt) for c in hole) == sorted(
        (a, b) for a in variants for b in variants
    )
    assert len({c.train.slug for c in hole}) == 3
    # one multi-task policy over the three lab tasks, evaluated on each
    multi = [c for c in cells if c.multitask]
    assert {c.train.slug for c in multi} == {multi[0].train.slug} and multi[0].train.tasks == LAB
    assert sorted(c.task for c in multi) == sorted(LAB) and multi[0].method.name == "TVF-DiT"
    assert len(cells) == 24 and len({c.train.slug for c in cells if c.train}) == 13
    # the budget arithmetic sits at the top of the spec, marked as an estimate
    head = (ROOT / "experiments" / "cpu-lab.toml").read_text().split("[experiment]")[0]
    assert "ESTIMATE" in head and "= 9079 s" in head


@pytest.mark.parametrize(
    ("preset", "message"),
    [
        (
            "paper",
            r"my\.toml: method\[0\]\.weights = \"sim\" with preset 'paper', which has real pretrained weights",
        ),
        ("smolvlm2", r"method\[0\]\.weights = \"sim\" with preset 'smolvlm2', which has real"),
        ("dinov3-smollm2", r"method\[0\]\.weights = \"sim\" with preset 'dinov3-smollm2', which has real"),
    ],
)
def test_sim_weights_are_refused_where_tvfdit_pretrain_builds_none(preset, message):
    raw = _raw()
    raw["method"][0].update(preset=preset, weights="sim")
    with pytest.raises(ConfigError, match=message) as err:
        parse_spec(raw, "my.toml")
    assert "\n" not in str(err.value)


def test_sim_weights_parse_for_the_small_dinov3_presets():
    raw = _raw()
    raw["method"][0].update(weights="sim", set=["chunk_size=16"])
    raw["method"].insert(1, {"name": "DINOv3 + SmolLM2", "preset": "dinov3-smollm2-tiny", "weights": "sim"})
    spec = parse_spec(raw)
    assert [m.weights for m in spec.methods] == ["sim", "sim", None]


def test_the_prompt_study_may_run_on_tasks_of_its_own():
    raw = _raw()
    raw["prompt_study"]["tasks"] = ["tube_arrangement_hole"]
    spec = parse_spec(raw)
    cells = plan_cells(spec)
    hole = [c for c in cells if c.task == "tube_arrangement_hole"]
    assert {c.train_prompt for c in hole} == {"irrelevant", "detailed"} and {c.method.name for c in hole} == {
        "TVF-DiT"
    }
    # the methods table keeps its own tasks, trained on the main prompt only and evaluated on it
    cube = [c for c in cells if c.task == "transfer_cube" and c.multitask is None and c.train is not None]
    assert [(c.train_prompt, c.eval_prompt) for c in cube] == [("detailed", "detailed")]
    records = [_rec("TVF-DiT", "tube_arrangement_hole", 3, 10, tp="irrelevant", ep="irrelevant"),
               _rec("TVF-DiT", "transfer_cube", 9, 10)]  # fmt: skip
    t = build_tables(spec, records)
    assert t["prompts"]["columns"] == ["tube_arrangement_hole", "average"]
    assert t["prompts"]["table"]["irrelevant"]["tube_arrangement_hole"]["successes"] == 3
    assert t["cross_prompt"]["table"]["detailed"]["detailed"] is None  # transfer_cube is not in the study
    raw["prompt_study"]["tasks"] = ["tube_arrangment_hole"]
    with pytest.raises(
        ConfigError, match=r"prompt_study\.tasks names an unknown task.*tube_arrangement_hole"
    ):
        parse_spec(raw, "my.toml")
