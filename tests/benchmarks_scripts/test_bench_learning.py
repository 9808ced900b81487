"""bench_learning.py report renders the saved points into its page's block: per seed, the means, and the rules."""

from __future__ import annotations

import json
import re

import pytest

import bench_learning
from racellm_env import behaviors

CONFIG = {"sft_steps": 32, "sft_batch_size": 4, "rl_steps": 8, "rl_prompts_per_step": 1, "num_generations": 4,
          "rl_learning_rate": 1e-5}  # fmt: skip


def evaluation(avg_improve: float, se: float) -> dict:
    per_behavior = {b: {"distinct_answers": 1} for b in behaviors.BEHAVIORS}
    return {"avg_improve": avg_improve, "avg_improve_se": se, "parse_rate": 1.0, "per_behavior": per_behavior,
            "seconds": 600.0}  # fmt: skip


def write_points(folder, points) -> None:
    """``points``: (seed, SFT AvgImprove, GRPO AvgImprove or None) of tag ``b4`` with 128 examples."""
    folder.mkdir(parents=True)
    for seed, sft, rl in points:
        point = {"examples": 128, "seed": seed, "preset": "cpu-quick", "tag": "b4", "config": CONFIG,
                 "sft": evaluation(sft, 0.5)}  # fmt: skip
        if rl is not None:
            point["rl"] = evaluation(rl, 0.6)
        (folder / f"sft-128-s{seed}-b4.json").write_text(json.dumps(point))
    (folder / "lines.json").write_text(
        json.dumps({"reference": evaluation(69.7, 0.5), "teacher": evaluation(75.1, 0.5)})
    )


def test_report_writes_the_seed_and_summary_tables_into_the_page_block(tmp_path):
    results, page = tmp_path / "learning", tmp_path / "learning.md"
    write_points(results, [(0, 75.1, 74.7), (1, 75.1, 75.1), (2, 53.3, None)])
    page.write_text("# Learning\n\n<!-- learning:dense:begin -->\nold\n<!-- learning:dense:end -->\n\nprose\n")
    figure = tmp_path / "learning.png"
    bench_learning.main(["report", "--results", str(results), "--page", str(page), "--figure", str(figure)])
    text = page.read_text()
    assert text.startswith("# Learning\n\n<!-- learning:dense:begin -->\n| dense variant | seed 0 | seed 1 | seed 2 |")
    assert text.endswith("<!-- learning:dense:end -->\n\nprose\n") and "old" not in text
    assert "| `b4`, 128 SFT examples in 32 steps of 4 | +75.1 ± 0.5 | +75.1 ± 0.5 | +53.3 ± 0.5 | +67.8 ± 12.6 |" in text
    assert "| + GRPO (8 steps of 1 prompt x 4, lr 1e-05) | +74.7 ± 0.6 | +75.1 ± 0.6 | - | +74.9 ± 0.3 |" in text
    assert "| b4 | 128 | 3 | +67.8 ± 12.6 | 0.5 | 100 | 1/1/1/1 | 10.0 | +74.9 ± 0.3 | -0.4, +0.0 |" in text
    assert "The rules on the same episodes (AvgImprove ± SE): reference +69.7 ± 0.5, teacher +75.1 ± 0.5." in text
    assert figure.stat().st_size > 0


def test_report_no_page_leaves_the_page(tmp_path, capsys):
    results, page = tmp_path / "learning", tmp_path / "learning.md"
    write_points(results, [(0, 75.1, None)])
    page.write_text("unchanged\n")
    bench_learning.main(["report", "--results", str(results), "--page", str(page), "--no-page",
                         "--figure", str(tmp_path / "f.png")])  # fmt: skip
    assert page.read_text() == "unchanged\n"
    assert "| `b4`, 128 SFT examples in 32 steps of 4 | +75.1 ± 0.5 | +75.1 ± - |" in capsys.readouterr().out


def test_report_without_points_says_what_to_run(tmp_path):
    with pytest.raises(SystemExit, match=re.escape("no sft-*.json points; run `bench_learning.py run` first")):
        bench_learning.main(["report", "--results", str(tmp_path), "--page", str(tmp_path / "p.md")])


def test_report_of_grpo_runs_states_the_gain_targets_and_draws_the_reward_curve(tmp_path):
    results, page = tmp_path / "cpu-rl", tmp_path / "learning.md"
    write_points(results, [(0, 28.0, 56.0), (1, 20.0, 44.0)])
    for path, zero in zip(sorted(results.glob("sft-*.json")), ([0.0, 0.5, 0.0], [0.5, 0.5, 0.0]), strict=True):
        point = json.loads(path.read_text())
        point["rl"].update(frac_reward_zero_std=zero, driving_reward=[0.1, 0.3, 0.5], reward=[3.1, 3.3, 3.5])
        path.write_text(json.dumps(point))
    page.write_text("<!-- learning:cpu-rl:begin -->\n<!-- learning:cpu-rl:end -->\n")
    curve = tmp_path / "curve.png"
    bench_learning.main(["report", "--results", str(results), "--page", str(page), "--block", "learning:cpu-rl",
                         "--figure", "none", "--curve", str(curve)])  # fmt: skip
    assert (
        "`b4`, 128 examples: GRPO gain +26.0 ± 2.8 points (lowest seed +24.0); SFT parse rate 100%, 100%; median "
        "share of groups with no reward spread 0.00, 0.50; RL stage 10, 10 min (seeds 0, 1)."
    ) in page.read_text()
    assert curve.stat().st_size > 0 and not (tmp_path / "learning.png").exists()


def test_report_says_how_many_times_grpo_trained_each_generation(tmp_path, capsys):
    results = tmp_path / "learning"
    write_points(results, [(0, 28.0, 50.0)])
    point = json.loads((results / "sft-128-s0-b4.json").read_text())
    point["config"] = {**CONFIG, "num_iterations": 2}
    (results / "sft-128-s0-b4.json").write_text(json.dumps(point))
    bench_learning.main(["report", "--results", str(results), "--no-page", "--figure", "none"])
    assert "| + GRPO (8 steps of 1 prompt x 4, lr 1e-05, each generation trained 2 times) | +50.0 ± 0.6 |" in (
        capsys.readouterr().out
    )


def test_a_grpo_point_keeps_the_steps_that_generated_when_each_generation_trains_twice(tmp_path, monkeypatch):
    """With num_iterations 2 every other step reuses its batch and logs no reward: the point keeps the others."""
    results, work = tmp_path / "results", tmp_path / "work"
    write_points(results, [])
    point = {"examples": 128, "seed": 0, "preset": "cpu-rl", "tag": "mu2", "config": CONFIG,
             "sft": evaluation(28.0, 0.5)}  # fmt: skip
    (results / "sft-128-s0-mu2.json").write_text(json.dumps(point))
    folder = work / "sft-128-s0-mu2"
    (folder / "rl").mkdir(parents=True)
    finished = {"eval": {**evaluation(5.7, 13.2), "tokens_per_answer": 126.0, "episodes": []}, "seconds": {"rl": 60.0}}
    (folder / "results.json").write_text(json.dumps(finished))
    generated = {"reward": 3.1, "rewards/driving/mean": 0.3, "groups/frac_reward_zero_std": 0.0}
    log = [{"step_time": 9.0, **generated}, {"step_time": 4.0}, {"step_time": 9.0, **generated}, {"step_time": 4.0}]
    (folder / "rl" / "log.json").write_text(json.dumps(log))
    monkeypatch.setattr(bench_learning, "run", lambda *a, **k: pytest.fail("the finished run is trained again"))
    bench_learning.main(["run", "--preset", "cpu-rl", "--examples", "128", "--rl", "--tag", "mu2",
                         "--set", "num_iterations=2", "--work", str(work), "--results", str(results)])  # fmt: skip
    rl = json.loads((results / "sft-128-s0-mu2.json").read_text())["rl"]
    assert (rl["reward"], rl["driving_reward"], rl["frac_reward_zero_std"]) == ([3.1, 3.1], [0.3, 0.3], [0.0, 0.0])
    assert rl["avg_improve"] == 5.7
