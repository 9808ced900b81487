"""Whole runs of every recipe on a tiny model: stages, pruning at the scheduled steps, sizes, results, resume."""

from __future__ import annotations

import json
import math
import shutil

import pytest
import torch
from transformers import TrainerControl, TrainerState, TrainingArguments

from bpf_prune import load_pruned
from bpf_train.config import resolve
from bpf_train.rewards import ZERO_STD
from bpf_train.run import prepare_folder, run
from bpf_train.stages import StageClock, last_checkpoint

QUICK = dict(
    sft_steps=2, sft_batch_size=2, sft_examples=4, teacher_budget=0, rl_steps=3, rl_prompts_per_step=1,
    num_generations=2, max_completion_length=8, micro_batch_size=2, reward_workers=1, reward_duration=1.0,
    history_samples=2, prompt_style="minimal", eval_episodes=1, save_steps=2, calibration_samples=2,
    prune_layers="all", eval_decision_cases=4, recovery_steps=2, target=0.3,
)  # fmt: skip
EXPECTED_EVENTS = {
    "dense": {},
    "ptp": {"rl": [3]},
    "ptp+r": {"rl": [3]},
    "sft-stage": {"sft": [1]},
    "bpf-rl": {"rl": [1, 2, 3]},
    "bpf-sft-rl": {"sft": [1], "rl": [1, 2, 3]},
}

pytestmark = pytest.mark.slow


def config_for(tmp_path, tiny_model_dir, recipe, **extra):
    values = {
        **QUICK,
        "recipe": recipe,
        "model": str(tiny_model_dir),
        "run_dir": str(tmp_path / recipe),
        **extra,
    }
    if recipe == "dense":
        values["target"] = 0.0
    return resolve(overrides=values)


def assert_same_model(actual_dir, expected_dir):
    """Same (pruned) shapes and the same weights within 1e-5."""
    expected, actual = load_pruned(expected_dir).state_dict(), load_pruned(actual_dir).state_dict()
    assert {k: v.shape for k, v in actual.items()} == {k: v.shape for k, v in expected.items()}
    for name, tensor in expected.items():
        torch.testing.assert_close(actual[name], tensor, atol=1e-5, rtol=1e-5, msg=name)


@pytest.mark.parametrize("recipe", list(EXPECTED_EVENTS))
def test_every_recipe_runs_prunes_on_schedule_and_evaluates(tmp_path, tiny_model_dir, recipe):
    config = config_for(tmp_path, tiny_model_dir, recipe)
    results = run(config)
    folder = config.folder
    for stage, steps in EXPECTED_EVENTS[recipe].items():
        log = json.loads((folder / stage / "log.json").read_text())
        assert [entry["step"] for entry in log if "prune/ratio" in entry] == steps
    assert (folder / "recovery" / "final").is_dir() == (recipe == "ptp+r")
    steps = [e for e in json.loads((folder / "rl" / "log.json").read_text()) if "step_time" in e]
    assert len(steps) == 3 and all(e["time/generation"] > 0 and e["time/rewards"] > 0 for e in steps)
    assert all({"spread/reward", "spread/driving", "spread/format"} <= set(e) for e in steps)
    # the zero-spread share of the groups as generated: TRL's own count under group scaling, in the results too
    assert all(e[ZERO_STD] == pytest.approx(e["frac_reward_zero_std"]) for e in steps)
    assert results["frac_reward_zero_std"]["rl"] == [e[ZERO_STD] for e in steps]
    if recipe == "dense":
        assert results["params"] == results["params_dense"] and not results["pruning"]
    else:
        final = results["pruning"][-1]
        assert final["prune/ratio"] == pytest.approx(0.3, abs=0.02)
        assert results["params"] == final["prune/params"] < results["params_dense"]
    evaluation = results["eval"]
    assert math.isfinite(evaluation["avg_improve"]) and 0 <= evaluation["parse_rate"] <= 1
    assert len(evaluation["episodes"]) == 20 and evaluation["tokens_per_answer"] > 0
    assert (folder / "results.json").is_file() and (folder / "reward_curve.png").is_file()
    with pytest.raises(ValueError, match="finished run"):
        run(config)


def test_grpo_trains_each_generation_num_iterations_times_and_prunes_between_generations(tmp_path, tiny_model_dir):
    config = config_for(tmp_path, tiny_model_dir, "bpf-rl", rl_steps=4, num_iterations=2)
    results = run(config)
    log = json.loads((config.folder / "rl" / "log.json").read_text())
    steps = [e for e in log if "step_time" in e]
    # one generation (and one scoring of its groups) every 2 optimizer steps: steps 1 and 3
    assert [e["step"] for e in steps] == [1, 2, 3, 4]
    assert [e["time/generation"] > 0 for e in steps] == [True, False, True, False]
    assert [e["step"] for e in steps if ZERO_STD in e] == [1, 3]
    assert results["frac_reward_zero_std"]["rl"] == [steps[0][ZERO_STD], steps[2][ZERO_STD]]
    events = [e["step"] for e in log if "prune/ratio" in e]
    assert events and all(step % 2 == 0 for step in events)  # never between a generation and its reuse
    assert results["pruning"][-1]["prune/ratio"] == pytest.approx(0.3, abs=0.02)
    assert math.isfinite(results["eval"]["avg_improve"])


def test_bf16_mixed_precision_trains_in_bfloat16_and_generates_and_keeps_weights_in_float32(tmp_path, tiny_model_dir):
    """(A pruning recipe's Taylor importance is computed in float32: its loss is not a training pass.)"""
    calls = set()  # (gradients on, CPU autocast on, output dtype) of every nn.Linear call in this process

    def record(module, _inputs, output):
        if isinstance(module, torch.nn.Linear):
            calls.add((torch.is_grad_enabled(), torch.is_autocast_enabled("cpu"), output.dtype))

    hook = torch.nn.modules.module.register_module_forward_hook(record)
    try:
        config = config_for(tmp_path, tiny_model_dir, "dense", mixed_precision="bf16", num_iterations=2)
        results = run(config)
    finally:
        hook.remove()
    assert {call for call in calls if call[0]} == {(True, True, torch.bfloat16)}  # every pass that trains
    assert (False, True, torch.bfloat16) in calls  # GRPO's old-policy log-probabilities, as the loss's
    assert (False, False, torch.float32) in calls  # generation and evaluation
    final = load_pruned(config.folder / "rl" / "final")
    assert {p.dtype for p in final.parameters()} == {torch.float32}
    assert math.isfinite(results["eval"]["avg_improve"])


def test_a_run_on_composed_relative_commands_trains_and_evaluates_them(tmp_path, tiny_model_dir):
    suite = {"target_speeds": "relative", "behaviors": ["smooth+refvel", "reverse"]}  # conditions: tested in the env
    results = run(config_for(tmp_path, tiny_model_dir, "dense", **suite))
    evaluation = results["eval"]
    assert set(evaluation["per_behavior"]) == {"smooth+refvel", "reverse"} and len(evaluation["episodes"]) == 10
    assert all(e["target_speed"] is not None for e in evaluation["episodes"] if e["behavior"] == "smooth+refvel")
    assert math.isfinite(evaluation["avg_improve"])


def test_decision_module_runs_and_reports_accuracy(tmp_path, tiny_model_dir):
    results = run(config_for(tmp_path, tiny_model_dir, "bpf-rl", module="decision"))
    evaluation = results["eval"]
    assert 0 <= evaluation["accuracy"] <= 1 and len(evaluation["cases"]) == 4
    labels, verdicts = zip(*((c["label"], c["verdict"]) for c in evaluation["cases"]), strict=True)
    assert evaluation["labels_adhering"] == sum(labels) / 4
    assert evaluation["answers_adhering"] == sum(v is True for v in verdicts) / 4


def test_bpf_train_eval_scores_the_final_model_again_and_through_a_decision_run(tmp_path, tiny_model_dir):
    from bpf_train.cli import main

    trained = run(config_for(tmp_path, tiny_model_dir, "ptp"))
    decision = config_for(tmp_path, tiny_model_dir, "dense", module="decision", run_dir=str(tmp_path / "judge"))
    run(decision, until="sft")
    folder = tmp_path / "ptp"
    assert main(["eval", str(folder)]) == 0  # the pruned rl/final, greedy: the same episodes again
    assert json.loads((folder / "results.json").read_text())["eval"]["episodes"] == trained["eval"]["episodes"]
    assert main(["eval", str(folder), "--decision-run", str(decision.folder)]) == 0  # the judge's sft/final
    results = json.loads((folder / "results.json").read_text())
    assert results["eval"]["episodes"] == trained["eval"]["episodes"]
    assert len(results["eval_cascade"]["episodes"]) == 20
    assert main(["eval", str(tmp_path / "none")]) == 2


def test_an_interrupted_run_resumes_with_its_pruned_architecture(tmp_path, tiny_model_dir):
    whole = config_for(tmp_path, tiny_model_dir, "bpf-sft-rl", rl_steps=4, save_steps=1)
    run(whole)
    interrupted = tmp_path / "interrupted"
    shutil.copytree(whole.folder, interrupted)
    # Lose everything after RL step 2 (after the first RL pruning event, before the others).
    for name in ("final", "checkpoint-3", "checkpoint-4", "log.json"):
        shutil.rmtree(interrupted / "rl" / name, ignore_errors=True)
        (interrupted / "rl" / name).unlink(missing_ok=True)
    (interrupted / "results.json").unlink()
    config = resolve(overrides={**whole.to_dict(), "run_dir": str(interrupted)})
    resumed = run(config)
    assert_same_model(interrupted / "rl" / "final", whole.folder / "rl" / "final")
    log = json.loads((interrupted / "rl" / "log.json").read_text())
    # Step 2's event comes back with the checkpoint's log and is not applied again.
    assert [e["step"] for e in log if "prune/ratio" in e] == [2, 3, 4]
    assert resumed["params"] == json.loads((whole.folder / "results.json").read_text())["params"]
    # The stage's seconds go on from the checkpoint's count instead of restarting.
    clock = {e["step"]: e["time/stage"] for e in log if "time/stage" in e}
    assert sorted(clock) == [1, 2, 3, 4] and list(clock.values()) == sorted(clock.values())
    assert resumed["seconds"]["rl"] == clock[4]


def test_a_run_stopped_after_its_last_rl_step_still_prunes_after_training(tmp_path, tiny_model_dir):
    whole = config_for(tmp_path, tiny_model_dir, "ptp", save_steps=1)
    run(whole)
    assert (whole.folder / "rl" / "checkpoint-3" / "rollouts.json").is_file()
    stopped = tmp_path / "stopped"
    shutil.copytree(whole.folder, stopped)
    # Training reached its last step and checkpoint, but the post-training prune never ran.
    shutil.rmtree(stopped / "rl" / "final")
    for name in ("rl/log.json", "results.json"):
        (stopped / name).unlink()
    resumed = run(resolve(overrides={**whole.to_dict(), "run_dir": str(stopped)}))
    assert_same_model(stopped / "rl" / "final", whole.folder / "rl" / "final")
    assert resumed["params"] < resumed["params_dense"]


def test_a_stage_before_a_finished_one_is_not_trained(tmp_path, tiny_model_dir):
    ptp = config_for(tmp_path, tiny_model_dir, "ptp")
    run(ptp)
    recovered = config_for(tmp_path, tiny_model_dir, "ptp+r")
    prepare_folder(recovered)
    shutil.copytree(ptp.folder / "rl", recovered.folder / "rl")  # its RL stage comes from the ptp run alone
    results = run(recovered)
    assert not (recovered.folder / "sft").exists()
    assert (recovered.folder / "recovery" / "final").is_dir()
    assert set(results["seconds"]) == {"rl", "recovery", "eval"}
    assert results["params"] == json.loads((ptp.folder / "results.json").read_text())["params"]


def test_the_stage_clock_adds_the_seconds_restored_with_a_checkpoint(tmp_path):
    state = TrainerState(log_history=[{"step": 2, "time/stage": 1000.0}])
    args, control, clock = TrainingArguments(str(tmp_path), report_to=[]), TrainerControl(), StageClock()
    clock.on_train_begin(args, state, control)
    for step in (3, 4):
        state.log_history.append({"step": step})
        clock.on_log(args, state, control, logs=state.log_history[-1])
    assert 1000.0 < state.log_history[1]["time/stage"] <= state.log_history[2]["time/stage"] < 1010.0


def test_a_checkpoint_cut_off_while_saving_is_skipped(tmp_path):
    for step, complete in ((2, True), (10, True), (12, False)):
        checkpoint = tmp_path / f"checkpoint-{step}"
        checkpoint.mkdir()
        if complete:
            (checkpoint / "trainer_state.json").write_text("{}")
    with pytest.warns(UserWarning, match="checkpoint-12 is incomplete"):
        assert last_checkpoint(tmp_path) == tmp_path / "checkpoint-10"
    assert last_checkpoint(tmp_path / "missing") is None


def test_a_final_save_cut_off_leaves_the_stage_to_resume(tmp_path, tiny_model_dir, monkeypatch):
    from transformers import PreTrainedTokenizerBase

    whole = config_for(tmp_path, tiny_model_dir, "dense", save_steps=1)
    run(whole, until="sft")
    cut = config_for(tmp_path, tiny_model_dir, "dense", save_steps=1, run_dir=str(tmp_path / "cut"))

    save = PreTrainedTokenizerBase.save_pretrained

    def full_disk_at_the_end(tokenizer, directory, *args, **kwargs):  # checkpoints are written, "final" not
        if "checkpoint-" not in str(directory):
            raise OSError(28, "No space left on device")
        return save(tokenizer, directory, *args, **kwargs)

    with monkeypatch.context() as patch:
        patch.setattr(PreTrainedTokenizerBase, "save_pretrained", full_disk_at_the_end)
        with pytest.raises(OSError, match="No space left"):
            run(cut, until="sft")
    assert not (cut.folder / "sft" / "final").exists()
    run(cut, until="sft")  # resumes from the stage's last checkpoint and writes the whole model
    assert_same_model(cut.folder / "sft" / "final", whole.folder / "sft" / "final")


def test_another_configuration_in_the_same_folder_is_refused(tmp_path, tiny_model_dir):
    config = config_for(tmp_path, tiny_model_dir, "dense")
    run(config, until="sft")
    other = resolve(overrides={**config.to_dict(), "sft_steps": 3})
    with pytest.raises(ValueError, match=r"another configuration .* sft_steps"):
        run(other)


def test_grpo_with_a_kl_term_starts_from_a_per_layer_sft_model(tmp_path, tiny_model_dir):
    from transformers import AutoModelForCausalLM

    config = config_for(tmp_path, tiny_model_dir, "bpf-sft-rl", beta=0.1, prune_layers=[1])
    run(config, until="sft")  # RL then starts from sft/final, reloaded with its per-layer sizes
    assert load_pruned(config.folder / "sft" / "final").config.bpf_layer_sizes
    results = run(config)
    steps = [e for e in json.loads((config.folder / "rl" / "log.json").read_text()) if "kl" in e]
    assert len(steps) == 3 and all(math.isfinite(e["kl"]) for e in steps)
    reference = AutoModelForCausalLM.from_pretrained(config.folder / "rl" / "reference")  # stock loading
    tokens = torch.tensor([[5, 9, 3, 7]])
    with torch.no_grad():
        expected = load_pruned(config.folder / "sft" / "final")(tokens).logits
        torch.testing.assert_close(reference(tokens).logits, expected)
    assert results["params"] < results["params_dense"]
