"""A run remembers its options: `tvfdit train --config run.toml`, the command line over the file, the
run's own options.toml on --resume (only --steps may change)."""

from __future__ import annotations

import pytest

from tvfdit import cli
from tvfdit.cli.run_options import OPTIONS_FILE, resolve, save_options
from tvfdit.config import ConfigError

REQUIRED = ("dataset", "out")


def _args(*argv: str):
    args = cli.build_parser().parse_args(["train", *argv])
    resolve(args, args.parser, REQUIRED)
    return args


def _run_options(args) -> dict:
    skip = {"config", "resume", "overwrite", "out", "func", "parser", "command", "debug", "version"}
    return {k: v for k, v in vars(args).items() if k not in skip}


def test_saved_options_read_back_as_the_same_run(tmp_path):
    first = _args("--dataset", "data/a", "--dataset", "data/b", "--out", str(tmp_path / "run"), "--preset", "tiny",
                  "--batch-size", "4", "--lr", "3e-4", "--set", "chunk_size=8", "--cpu", "--camera", "top=cam_high")  # fmt: skip
    file = save_options(tmp_path / "run", first, first.parser)
    again = _args("--config", str(file), "--out", str(tmp_path / "other"))
    assert _run_options(again) == _run_options(first)
    assert again.dataset == ["data/a", "data/b"] and again.batch_size == 4 and again.cpu is True


def test_the_command_line_overrides_the_file_even_with_a_default_value(tmp_path):
    file = tmp_path / "run.toml"
    file.write_text('dataset = ["data/a"]\nout = "runs/a"\npreset = "tiny"\nbatch_size = 4\nsteps = 10\n')
    args = _args("--config", str(file), "--batch-size", "8", "--preset", "paper")
    assert (args.batch_size, args.preset, args.steps, args.out) == (8, "paper", 10, "runs/a")
    assert args.lr is None and args.cpu is False  # neither here nor there: the default


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("batch_sise = 4", r"unknown option 'batch_sise'\. Did you mean 'batch_size'\?"),
        ("prompt_variant = 'terse'", r"prompt_variant = 'terse' is not one of \['irrelevant', 'concise', 'detailed'\]"),
        ("cpu = 1", r"cpu = 1 is a flag; write cpu = true or false"),
        ("steps = 'many'", r"steps = 'many' is not a int"),
    ],
)
def test_a_bad_key_or_value_in_the_file_is_refused_naming_it(tmp_path, text, message):
    file = tmp_path / "run.toml"
    file.write_text(f'dataset = ["d"]\nout = "o"\n{text}\n')
    with pytest.raises(ConfigError, match=message):
        _args("--config", str(file))


def test_dataset_and_out_must_come_from_somewhere():
    with pytest.raises(ConfigError, match=r"--dataset is needed: give it, or write dataset = "):
        _args("--out", "runs/x")


def test_resume_reads_the_runs_options_and_refuses_a_changed_one(tmp_path):
    run = tmp_path / "run"
    first = _args(
        "--dataset", "data/a", "--out", str(run), "--preset", "tiny", "--lr", "3e-4", "--steps", "10"
    )
    save_options(run, first, first.parser)
    resumed = _args("--out", str(run), "--resume", "--steps", "20")
    assert resumed.dataset == ["data/a"] and resumed.preset == "tiny" and resumed.lr == 3e-4
    assert resumed.steps == 20
    with pytest.raises(
        ConfigError, match=r"--resume: --lr: run 0\.0003, now 0\.001 .*only --steps may change"
    ):
        _args("--out", str(run), "--resume", "--lr", "1e-3")
    assert _args("--out", str(run), "--resume", "--lr", "3e-4").lr == 3e-4  # the same value: fine


def test_tvfdit_train_saves_its_options_and_resumes_from_them(dataset_root, tmp_path, capsys):
    run = tmp_path / "run"
    common = ["--no-progress", "--batch-size", "2", "--val-fraction", "0", "--val-every", "0",
              "--checkpoint-every", "0", "--warmup", "0"]  # fmt: skip
    assert cli.main(["train", "--dataset", str(dataset_root), "--out", str(run), "--preset", "tiny",
                     "--steps", "1", "--grad-accum", "1", *common]) == 0  # fmt: skip
    assert 'preset = "tiny"' in (run / OPTIONS_FILE).read_text()
    assert cli.main(["train", "--out", str(run), "--resume", "--steps", "2"]) == 0
    assert (run / "checkpoints" / "step-000000002").is_dir()
    assert "steps = 2" in (run / OPTIONS_FILE).read_text()
