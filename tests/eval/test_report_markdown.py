"""The evaluation report's Markdown: the task's own figures per episode, causes counted by category."""

from tvfdit.eval.evaluate import render_markdown


def _report(per_episode: list[dict], causes: dict[str, int]) -> dict:
    return {
        "task": "powder_transfer",
        "episodes": len(per_episode),
        "successes": sum(e["success"] for e in per_episode),
        "success_rate": sum(e["success"] for e in per_episode) / len(per_episode),
        "success_rate_wilson95": [0.1, 0.9],
        "prompt": "put powder into a tube.",
        "rollout": {
            "query_every": 4,
            "latency_ticks": 0,
            "ensemble": {"mode": "temporal", "m": 0.01},
            "disturbance": None,
        },
        "task_metrics_mean": {"scooped": 9.5, "transferred_fraction": 0.45},
        "smoothness": {
            "seam_jump_mean": 0.01,
            "seam_jump_max": 0.02,
            "jerk_mean": 1e-3,
            "safety_limited_share": 0.0,
            "rate_limited_share": 0.0,
        },
        "stage_names": {"4": "spoon over the tube", "5": "poured"},
        "reward_stages": {"4": 1, "5": 1},
        "failure_causes": causes,
        "per_episode": per_episode,
        "videos": [],
    }


def test_per_episode_table_has_a_column_per_task_figure():
    episodes = [
        {"seed": 3, "success": True, "max_reward": 5, "stage": "poured", "steps": 595, "seam_jump": 0.01,
         "jerk": 1e-3, "failure": None, "metrics": {"scooped": 12, "transferred_fraction": 0.9}},
        {"seed": 4, "success": False, "max_reward": 4, "stage": "spoon over the tube", "steps": 595,
         "seam_jump": 0.02, "jerk": 2e-3, "failure": "spilled (under 50% reached the tube)",
         "metrics": {"scooped": 7, "transferred_fraction": 0.0}},
    ]  # fmt: skip
    md = render_markdown(_report(episodes, {"spilled (under 50% reached the tube)": 1}))
    lines = md.splitlines()
    header = next(line for line in lines if line.startswith("| seed |"))
    assert header.endswith("| failure | scooped | transferred fraction |")
    assert lines[lines.index(header) + 1] == "|---|---|---|---|---|---|---|---|---|"
    assert "| 3 | yes | 5: poured | 595 | 0.0100 | 1.00e-03 |  | 12 | 0.9 |" in lines
    assert (
        "| 4 | no | 4: spoon over the tube | 595 | 0.0200 | 2.00e-03 | spilled (under 50% reached the tube) | 7 | 0 |"
        in lines
    )
    assert "| spilled (under 50% reached the tube) | 1 |" in lines
