"""weights = "sim" in an experiment: the sim-pretrained encoders are one stage, built once before the
cells that need them, and every cell's policy loads the folder's towers (the others named random)."""

from __future__ import annotations

from pathlib import Path

from tvfdit.experiment.runner import ExperimentRunner
from tvfdit.experiment.spec import parse_spec

SPEC = {
    "experiment": {"name": "sim", "device": "cpu", "tasks": ["transfer_cube", "insertion"], "eval_episodes": 2},
    "method": [
        {"name": "TVF-DiT", "preset": "tiny", "weights": "sim"},
        {"name": "DINOv3 + SmolLM2", "preset": "dinov3-smollm2-tiny", "weights": "sim"},
        {"name": "random TVF-DiT", "preset": "tiny", "weights": "random"},
    ],
    "multitask": [{"name": "both", "method": "TVF-DiT", "tasks": ["transfer_cube", "insertion"]}],
}  # fmt: skip
REPORT = {"successes": 1, "episodes": 2, "success_rate": 0.5, "success_rate_wilson95": [0.09, 0.91],
          "reward_stages": {"0": 1, "4": 1}}  # fmt: skip


def test_the_runner_builds_the_sim_weights_once_and_every_cell_loads_them(tmp_path, monkeypatch):
    folder = tmp_path / "weights"
    (folder / "dinov3").mkdir(parents=True)  # what tvfdit pretrain writes today: the ViT only
    calls = []

    def stage(preset, progress=True, log=print, command=None):
        calls.append(preset)
        return folder

    monkeypatch.setattr("tvfdit.pipeline.pretrain_stage", stage)
    configs = {}

    def evaluate(self, cell):
        assert calls, "a cell ran before the sim weights were built"
        configs[cell.slug] = self.policy_config(cell.method)
        self.result_path(cell).parent.mkdir(parents=True)  # what the evaluation writes its report into
        return REPORT

    monkeypatch.setattr(ExperimentRunner, "_evaluate", evaluate)
    runner = ExperimentRunner(parse_spec(SPEC, "sim.toml"), tmp_path / "exp", log=lambda _: None)
    records = runner.run()
    # 2 sim methods x 2 tasks + the two-task policy's 2 cells need them; tiny and dinov3-smollm2-tiny
    # share one ViT, so one stage for all
    assert calls == ["tiny"] and len(records) == 8
    dino = str((folder / "dinov3").resolve())
    for r in records:
        cfg = configs[r["cell"]]
        if r["method"] == "random TVF-DiT":
            assert cfg.encoder.weights == "random"
            assert (r["encoder_weights"], r["pretrained_towers"], r["random_towers"]) == (
                "random", [], ["dinov3", "siglip2"])  # fmt: skip
            continue
        assert cfg.encoder.tower_weights("dinov3") == "pretrained" and cfg.encoder.dinov3.hub_id == dino
        other = "smollm2" if r["method"] == "DINOv3 + SmolLM2" else "siglip2"
        assert cfg.encoder.random_towers == (other,)
        assert (r["encoder_weights"], r["pretrained_towers"], r["random_towers"]) == (
            "sim",
            ["dinov3"],
            [other],
        )
    md = _tables(runner, records, tmp_path)
    assert (
        "| sim: dinov3 pretrained, siglip2 random |" in md
        and "encoder weights: random, sim (sim: pretrained" in md
    )
    # a rerun with every cell done builds nothing
    calls.clear()
    ExperimentRunner(parse_spec(SPEC, "sim.toml"), tmp_path / "exp", log=lambda _: None).run()
    assert calls == []


def _tables(runner: ExperimentRunner, records: list, tmp_path: Path) -> str:
    from tvfdit.experiment import write_outputs

    write_outputs(runner.spec, tmp_path / "exp", records, 1.0, total_cells=len(runner.cells))
    return (tmp_path / "exp" / "tables.md").read_text()
