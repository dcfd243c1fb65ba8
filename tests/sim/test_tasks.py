"""The task registry: every task's stages, prompts and the bench that measures its expert."""

from __future__ import annotations

import json

import pytest

pytest.importorskip("gym_aloha")

from tvfdit.sim import prompts, scenes
from tvfdit.sim.names import TASKS

PAPER_IRRELEVANT = "this is a test sentence that is not related to the robot's task."


@pytest.mark.parametrize("task", TASKS)
def test_every_task_has_named_stages_and_the_papers_prompts(task):
    spec = scenes.task_spec(task)
    assert spec.name == task and spec.max_reward == len(spec.stages) >= 4
    assert spec.stage_name(0) == "nothing" and spec.stage_name(spec.max_reward) == spec.stages[-1]
    with pytest.raises(ValueError, match=f"reward stages 0..{spec.max_reward}"):
        spec.stage_name(spec.max_reward + 1)
    assert all(0 < t < spec.episode_len for t in spec.checks)
    variants = prompts.prompt_variants(task)
    assert set(variants) == set(prompts.VARIANTS)
    assert variants["irrelevant"] == PAPER_IRRELEVANT  # the paper's prompt (a), for every task
    assert variants["concise"] != variants["detailed"]


def test_unknown_task_names_the_choices():
    with pytest.raises(ValueError, match="tube_cleaning"):
        scenes.task_spec("tube_washing")


def test_bench_sim_reports_a_tasks_step_time_and_expert(capsys):
    from tvfdit.cli.app import main

    assert main(["bench", "sim", "--task", "insertion", "--steps", "3", "--image-size", "32",
                 "--expert-seeds", "1", "--json"]) == 0  # fmt: skip
    out = json.loads(capsys.readouterr().out)
    assert set(out["step"]) == {"insertion"} and out["step"]["insertion"]["steps"] == 3
    r = out["experts"]["insertion"]
    assert r["seeds"] == 1 and r["approach_noise"] == 0.05 and r["success"] == 1
    assert r["stages"]["4: peg inserted"] == 1 and sum(r["stages"].values()) == 1


def test_bench_sim_along_the_expert_times_its_whole_episode(capsys):
    from tvfdit.cli.app import main

    assert main(["bench", "sim", "--task", "insertion", "--steps", "2", "--image-size", "32",
                 "--along-expert", "--json"]) == 0  # fmt: skip
    step = json.loads(capsys.readouterr().out)["step"]["insertion"]
    along = step["along_expert"]
    # the expert's seed-0 episode, step for step: it ends with the peg inserted, as the expert's does
    assert along["steps"] == scenes.task_spec("insertion").episode_len and along["reward"] == 4
    assert along["seed"] == 0 and along["approach_noise"] == 0.05
    assert 0 < along["step_ms"]["p50"] <= along["step_ms"]["p99"] and along["total_ms"]["p50"] > 0
    assert step["steps"] == 2  # the start-pose timing is unchanged beside it
