"""multi_turn.py's table: both turns per answerer, and the share of second answers that changed."""

from __future__ import annotations

import multi_turn
from racellm_env import behaviors


def turn(params: dict, improvement: float) -> dict:
    return {"params": params, "improvement": improvement, "driven": True}


def test_page_table_gives_both_turns_and_the_changed_answers():
    episodes = [
        {"behavior": "refvel", "turns": [turn({"v_max": 3.0}, 0.8), turn({"v_max": 3.0}, 0.9)]},
        {"behavior": "refvel", "turns": [turn({"v_max": 3.0}, 0.8), turn({"v_max": 2.5}, 0.7)]},
        {"behavior": "reverse", "turns": [turn({}, -4.0)]},  # ended after turn 1: not counted as changed
    ]
    summary = multi_turn.summary(episodes)
    assert summary["turn_2"]["driven"] == 2 / 3
    assert multi_turn.changed_answers(episodes) == 0.5
    results = {"command": "python benchmarks/multi_turn.py --run runs/x", "answerers": {
        "model:runs/x/rl": {**summary, "episodes": episodes}}}  # fmt: skip
    for name in behaviors.BEHAVIORS:  # the behaviours not played read 0
        for key in ("turn_1", "turn_2"):
            summary[key]["per_behavior"].setdefault(name, 0.0)
    table = multi_turn.page_table(results)
    assert "| `runs/x/rl` | 1 | " in table and "| 100% |  |" in table
    assert table.splitlines()[3].endswith("| 67% | 50% |")
    assert table.endswith("Command: `python benchmarks/multi_turn.py --run runs/x`.")
