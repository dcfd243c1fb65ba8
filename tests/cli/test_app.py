"""The command line's frame: every command registered, ``--help`` without heavy imports, a damaged
checkpoint as one line."""

import subprocess
import sys

from tvfdit.cli import build_parser, main

COMMANDS = [
    "info",
    "convert",
    "cache",
    "run",
    "serve",
    "train",
    "eval",
    "explain",
    "demo",
    "experiment",
    "sim",
    "pretrain",
    "record",
    "bench",
]


def _choices(parser):
    return next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction").choices


def test_every_command_and_benchmark_is_registered_under_its_name(capsys):
    commands = _choices(build_parser())
    assert list(commands) == COMMANDS
    assert list(_choices(commands["bench"])) == ["inference", "train", "runtime", "server", "sim", "robot"]
    assert main([]) == 2  # no command: the help


def test_bench_help_names_the_benchmarks():
    proc = subprocess.run(
        [sys.executable, "-m", "tvfdit", "--help"], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0 and "benchmarks: inference, train, runtime, server, sim, robot" in proc.stdout


def test_the_parser_imports_no_torch_or_simulator():
    code = (
        "import sys; from tvfdit.cli import build_parser; build_parser(); "
        "print(sorted(m for m in ('torch', 'mujoco', 'transformers') if m in sys.modules))"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True
    )
    assert proc.stdout.strip() == "[]"


def test_a_directory_without_config_json_is_one_line_naming_it(tmp_path, capsys):
    assert main(["serve", "--checkpoint", str(tmp_path / "nothing"), "--port", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("tvfdit serve: error:") and "\n" not in err
    assert "is not a tvfdit checkpoint: config.json is missing" in err


def test_a_bad_demo_option_is_one_line(capsys, tmp_path):
    assert main(["demo", "--steps", "0", "--out", str(tmp_path / "demo")]) == 2
    err = capsys.readouterr().err
    assert err.strip() == "tvfdit demo: error: DemoConfig.steps=0 must be >= 1"
    assert not (tmp_path / "demo").exists()  # refused before any stage ran
