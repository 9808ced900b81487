"""Evaluation scores reach the run's trackers: TensorBoard's event file, read back."""

from __future__ import annotations

import math

import pytest

from bpf_train.config import resolve
from bpf_train.run import run
from bpf_train.tracking import evaluation_scores, report_evaluation

EVALUATION = {
    "avg_improve": -38.5,
    "per_behavior": {"refvel": {"error": 3.02, "default_error": 2.27, "error_name": "E_v"}},
    "smooth_error": math.nan,
    "parse_rate": 0.9,
    "episodes": [{"reward": 1.0}],
}


def scalars(folder):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    (run,) = folder.glob("runs/*")
    events = EventAccumulator(str(run))
    events.Reload()
    return {tag: [(s.step, s.value) for s in events.Scalars(tag)] for tag in events.Tags()["scalars"]}


def test_scores_are_the_finite_numbers_of_an_evaluation_with_their_nested_keys():
    assert evaluation_scores(EVALUATION) == {
        "eval_avg_improve": -38.5,
        "eval_per_behavior/refvel/error": 3.02,
        "eval_per_behavior/refvel/default_error": 2.27,
        "eval_parse_rate": 0.9,
    }


def test_evaluation_scores_land_in_tensorboard(tmp_path):
    report_evaluation(resolve(overrides={"report_to": "tensorboard"}), tmp_path, EVALUATION, step=8)
    logged = scalars(tmp_path / "eval")
    assert logged == {
        key.replace("eval_", "eval/"): [(8, pytest.approx(value))]
        for key, value in evaluation_scores(EVALUATION).items()
    }


def test_nothing_is_written_without_a_tracker(tmp_path):
    report_evaluation(resolve(), tmp_path, EVALUATION, step=8)
    assert not list(tmp_path.iterdir())


@pytest.mark.slow
def test_a_run_reports_losses_reward_terms_pruning_events_and_scores_to_tensorboard(tmp_path, tiny_model_dir):
    from test_run import config_for

    config = config_for(tmp_path, tiny_model_dir, "bpf-sft-rl", report_to="tensorboard")
    results = run(config)
    sft, rl, evaluation = (scalars(config.folder / stage) for stage in ("sft", "rl", "eval"))
    for logged, events, steps in ((sft, [1], config.sft_steps), (rl, [1, 2, 3], config.rl_steps)):
        for name in ("ratio", "params", "seconds"):
            assert [step for step, _ in logged[f"train/prune/{name}"]] == events
        assert [step for step, _ in logged["train/loss"]] == list(range(1, steps + 1))
    assert rl["train/prune/params"][-1][1] == results["params"]
    for term in ("driving", "format", "extraction", "validity"):
        assert [step for step, _ in rl[f"train/rewards/{term}/mean"]] == [1, 2, 3]
    assert evaluation["eval/avg_improve"] == [(3, pytest.approx(results["eval"]["avg_improve"]))]
