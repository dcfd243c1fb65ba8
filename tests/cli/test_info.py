import json
import subprocess
import sys

import pytest

from tvfdit.cli import main


def test_info_paper_json_matches_the_paper(capsys):
    assert main(["info", "--preset", "paper", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    p = {k: v["total"] / 1e6 for k, v in info["parameters"].items()}
    assert abs(p["dinov3"] - 21.6) <= 0.5
    assert abs(p["siglip2_vision"] + p["siglip2_text"] - 375) <= 5
    assert 30 <= p["adapter"] <= 38
    assert 42 <= p["action_expert"] <= 48
    assert p["total"] < 500
    par = info["parameters"]
    assert par["adapter"]["frozen"] == 0 and par["dinov3"]["trainable"] == 0
    assert par["total"]["trainable"] == par["adapter"]["total"] + par["action_expert"]["total"]
    total = par["total"]["total"]
    assert info["weight_memory_bytes"] == {"fp32": 4 * total, "bf16": 2 * total}


def test_info_paper_prints_counts_beside_table_i(capsys):
    assert main(["info", "--preset", "paper"]) == 0
    out = capsys.readouterr().out
    rows = {line.split()[0]: line.split()[1:] for line in out.split("paper Table I")[1].splitlines()[1:5]}
    assert rows == {
        "dinov3": ["21.59M", "21M"],
        "siglip2": ["375.19M", "375M"],
        "adapter": ["35.13M", "33M"],
        "action_expert": ["42.97M", "45M"],
    }
    assert "decoder_blocks 33.62M" in out and "cross_attention 4.21M" in out


def test_info_breakdown_adds_up_to_each_part(capsys):
    assert main(["info", "--preset", "paper", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    for part, groups in info["breakdown"].items():
        assert sum(groups.values()) == info["parameters"][part]["total"], part
    assert info["paper_table_i_millions"]["adapter"] == 33


@pytest.mark.parametrize(
    "preset,part,expected", [("smolvlm2", "smolvlm2", 256), ("dinov3-smollm2", "smollm2", 135)]
)
def test_info_baselines(capsys, preset, part, expected):
    assert main(["info", "--preset", preset, "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert abs(info["parameters"][part]["total"] / 1e6 - expected) < 2


def test_info_table_and_unknown_preset(capsys):
    assert main(["info", "--preset", "tiny"]) == 0
    out = capsys.readouterr().out
    assert "action_expert" in out and "bf16" in out
    assert main(["info", "--preset", "tinny"]) == 2
    assert "Did you mean 'tiny'" in capsys.readouterr().err


def test_console_script_runs():
    out = subprocess.run(
        [sys.executable, "-m", "tvfdit", "--version"], capture_output=True, text=True, check=True
    )
    assert out.stdout.strip()
