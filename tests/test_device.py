"""``--device auto``: CUDA when present, else the CPU, in one helper; every command that runs a model
takes it by default; the experiment runner evaluates on its spec's device."""

from __future__ import annotations

import pytest
import torch

from tvfdit.cli import build_parser
from tvfdit.config import ConfigError
from tvfdit.experiment.runner import ExperimentRunner
from tvfdit.experiment.spec import parse_spec
from tvfdit.hardware import resolve_device

MODEL_COMMANDS = (
    ["serve"],
    ["run"],
    ["eval"],
    ["explain"],
    ["cache"],
    ["bench", "inference"],
    ["bench", "train"],
)


@pytest.fixture(params=[True, False], ids=["cuda", "no-cuda"])
def cuda(request, monkeypatch) -> bool:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: request.param)
    return request.param


def test_auto_is_cuda_when_present_else_the_cpu(cuda):
    want = "cuda" if cuda else "cpu"
    assert resolve_device("auto").type == want
    assert resolve_device(None).type == want
    assert resolve_device("cpu") == torch.device("cpu")


def test_cuda_asked_for_where_there_is_none_names_the_fix(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ConfigError, match=r"--device cuda:1 .*no CUDA device.*--device cpu or auto"):
        resolve_device("cuda:1")
    with pytest.raises(ConfigError, match=r"--device 'gpu' is not a torch device; use auto"):
        resolve_device("gpu")


def _subparser(path: list[str]):
    import argparse

    parser = build_parser()
    for name in path:
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        parser = sub.choices[name]
    return parser


@pytest.mark.parametrize("command", MODEL_COMMANDS, ids=" ".join)
def test_every_command_that_runs_a_model_defaults_to_auto(command):
    device = next(a for a in _subparser(command)._actions if a.dest == "device")
    assert device.default == "auto"


@pytest.mark.parametrize("spec_device", ["auto", "cuda", "cpu"])
def test_the_experiment_runner_evaluates_on_the_specs_device(spec_device, monkeypatch, tmp_path):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    raw = {
        "experiment": {"name": "t", "device": spec_device, "tasks": ["transfer_cube"]},
        "method": [{"name": "TVF-DiT", "preset": "tiny"}],
    }
    runner = ExperimentRunner(parse_spec(raw), tmp_path, log=lambda *a: None, progress=False)
    assert runner._eval_device() == ("cpu" if spec_device == "cpu" else "cuda")
