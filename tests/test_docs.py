"""The README's facts that code defines: the number of tasks, the wire protocol, no dated status line;
the ``--preset`` help lists every preset."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from tvfdit.cli import build_parser
from tvfdit.config import PRESETS
from tvfdit.runtime.server import PROTOCOL_VERSION
from tvfdit.sim.names import TASKS

README = (Path(__file__).resolve().parents[1] / "README.md").read_text()
NUMBERS = ("one", "two", "three", "four", "five", "six", "seven", "eight", "nine", "ten")


def test_readme_counts_the_simulation_tasks():
    said = re.search(r"(\w+) tasks on the bimanual", README)
    assert said is not None
    assert said.group(1).lower() == NUMBERS[len(TASKS) - 1]


def test_readme_names_the_servers_wire_protocol():
    assert re.findall(r"msgpack, protocol (\d+)", README) == [str(PROTOCOL_VERSION)]


def test_readme_keeps_no_dated_status_line():
    assert not re.search(r"\*\*Status\*\* \(\d{4}-\d{2}-\d{2}", README)
    assert "docs/benchmarks.md" in README


@pytest.mark.parametrize("command", ["info", "cache", "train"])
def test_preset_help_lists_every_preset(command):
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    preset = next(a for a in sub.choices[command]._actions if a.dest == "preset")
    listed = re.findall(r"[\w-]+", preset.help.split(":", 1)[1].split("(")[0])
    assert listed == list(PRESETS)
