"""The schedule study: the report's tables and the plan on synthetic results; on the tiny model an arm's results
file and resume, the steps shared between arms (exact against an arm that trains alone) and what a finished
arm frees, the cascade and the deployment table."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from bpf_prune import load_pruned
from bpf_train.study import arms, cascade, cli, deploy, plan, reference, report, results, settings

QUANT_FIDELITY = Path(__file__).parents[2] / "benchmarks" / "quant_fidelity.py"


def arm(folder: Path, recipe: str, target: float, seed: int, score: float, *, module="mpc", model="big",
        params=None, old=False, error=0.5):  # fmt: skip
    """A synthetic arm summary; ``old``: as an earlier study wrote it (no kind, no module, no module in the name)."""
    behavior = {"error": error, "default_error": 1.0, "improvement": 0.5}
    evaluation = (
        {"avg_improve": score, "parse_rate": 1.0, "tokens_per_answer": 80.0,
         "per_behavior": dict.fromkeys(("centerline", "refvel", "reverse", "smooth"), behavior)}
        if module == "mpc"
        else {"accuracy": score / 100, "format_rate": 0.9, "tokens_per_answer": 30.0, "labels_adhering": 0.46,
              "answers_adhering": 0.5}
    )  # fmt: skip
    summary = {"kind": "arm", "module": module, "model": model, "recipe": recipe, "target": target,
               "seed": seed, "params": params or (100e6 if recipe == "dense" else 80e6), "eval": evaluation,
               "config": {"eval_decision_cases": 200},
               "seconds": {"sft": 100.0, "rl": 200.0, "eval": 50.0},
               "own_seconds": {"sft": 0.0 if recipe == "bpf-rl" else 100.0, "rl": 200.0, "eval": 50.0}}  # fmt: skip
    if old:
        del summary["kind"], summary["module"]
    path = folder / f"{'' if old else module + '-'}{model}-{recipe}-{target:g}-s{seed}.json"
    path.write_text(json.dumps(summary))
    return path


def tables(text: str) -> dict[str, dict[str, str]]:
    """Markdown section title -> {arm -> its table row}."""
    found, title = {}, None
    for line in text.splitlines():
        if line.startswith("#"):
            title = line.lstrip("# ")
            found[title] = {}
        elif line.startswith("| ") and title and not line.startswith("| model"):
            found[title][line.split("|")[2].strip()] = line
    return found


def test_removed_parameters_per_lost_point_and_the_smaller_model_baseline(tmp_path):
    arm(tmp_path, "dense", 0.0, 0, 40.0)
    arm(tmp_path, "ptp", 0.2, 0, 28.0)
    arm(tmp_path, "ptp", 0.2, 1, 32.0)
    arm(tmp_path, "bpf-rl", 0.2, 0, 45.0)
    arm(tmp_path, "sft-stage", 0.2, 0, 39.9999)  # the dense answers, one float rounding lower
    arm(tmp_path, "dense", 0.0, 0, 20.0, model="small", params=50e6)
    text = report.report(tmp_path, tmp_path / "figures")
    rows = tables(text)
    assert "| 30.0 ± 2.8 | 2.00 |" in rows["big, 20%"]["ptp"]  # 20 M removed for 10 points lost
    assert "| no loss |" in rows["big, 20%"]["bpf-rl"]
    assert "| no loss |" in rows["big, 20%"]["sft-stage"]
    assert "| 40.0 ± - | - |" in rows["big, 20%"]["dense"]
    assert "| 20.0 ± - | 2.50 |" in rows["small"]["dense"]  # the pick-a-smaller-model baseline
    assert list(rows)[1] == "big, 20%"  # the largest model first
    for name in ("study_mpc_pareto.png", "study_mpc_efficiency.png"):
        assert (tmp_path / "figures" / name).is_file()


def test_paired_differences_decide_the_ordering_per_ratio(tmp_path):
    # At 20% the paper's ordering holds on 3 seeds; at 45% bpf-rl's gain over ptp+r is within its spread.
    at20 = {"ptp": [0, 1, 2], "ptp+r": [10, 11, 12], "sft-stage": [-5, -5, -6], "bpf-rl": [20, 22, 21],
            "bpf-sft-rl": [29, 31, 33]}  # fmt: skip
    at45 = {**at20, "bpf-rl": [30, 5, 10]}
    for target, scores in ((0.2, at20), (0.45, at45)):
        for recipe, values in scores.items():
            for seed, value in enumerate(values):
                arm(tmp_path, recipe, target, seed, float(value))
    arm(tmp_path, "dense", 0.0, 0, 50.0)
    text = report.report(tmp_path, tmp_path)
    assert text.startswith("## MPC module")  # no study v1 label
    assert "- paired bpf-sft-rl - ptp+r: 20.0 ± 1.0 points (s0 +19.0, s1 +20.0, s2 +21.0)" in text
    assert "- paired bpf-rl - ptp+r: 10.0 ± 1.0 points (s0 +10.0, s1 +11.0, s2 +9.0)" in text
    assert (
        "at 20%, the paper's ordering (bpf-sft-rl >= bpf-rl > ptp+r >= ptp, sft-stage lowest) holds: " in text
    )
    assert "bpf-rl > ptp+r (+10.0 ± 1.0)" in text
    # 45%: d = (20, -6, -2), mean 4.0 < sd 14.0: the strict link fails, and only it.
    assert "at 45%, the paper's ordering (bpf-sft-rl >= bpf-rl > ptp+r >= ptp, sft-stage lowest) does not hold; " \
        "failing: bpf-rl > ptp+r (+4.0 ± 14.0)." in text  # fmt: skip
    assert "| 21.0 ± 1.0 |" in tables(text)["big, 20%"]["bpf-rl"]


def test_the_ordering_is_undecided_without_paired_seeds_or_arms(tmp_path):
    for recipe in ("ptp", "ptp+r", "sft-stage", "bpf-rl", "bpf-sft-rl"):
        arm(tmp_path, recipe, 0.2, 0, 10.0)
    arm(tmp_path, "bpf-rl", 0.45, 0, 10.0)
    text = report.report(tmp_path, tmp_path)
    assert "at 20%, the paper's ordering (bpf-sft-rl >= bpf-rl > ptp+r >= ptp, sft-stage lowest) cannot be " \
        "decided yet: fewer than 2 seeds paired for some arms." in text  # fmt: skip
    assert "cannot be decided yet: no ptp, ptp+r, sft-stage, bpf-sft-rl result" in text


def pruned_sft(folder: Path, ratio: float, seed: int, score: float, model="big") -> None:
    """A synthetic reference: the dense SFT model of ``seed`` pruned once to ``ratio`` (0: not pruned)."""
    summary = {"kind": "reference", "module": "mpc", "ratio": ratio, "seed": seed, "config": {"model": model},
               "eval": {"avg_improve": score}}  # fmt: skip
    (folder / f"mpc-sft-pruned-{ratio:g}-s{seed}.json").write_text(json.dumps(summary))


def test_the_rl_gain_kept_is_measured_against_the_sft_model_pruned_once(tmp_path):
    for seed, (sft, rl, pruned, bpf) in enumerate(((30.0, 60.0, 20.0, 50.0), (20.0, 40.0, 10.0, 10.0))):
        arm(tmp_path, "dense", 0.0, seed, rl)
        arm(tmp_path, "bpf-rl", 0.2, seed, bpf)
        pruned_sft(tmp_path, 0.0, seed, sft)
        pruned_sft(tmp_path, 0.2, seed, pruned)
    arm(tmp_path, "ptp", 0.2, 0, 35.0)  # no reference is missing: ptp's seed 0 is reported alone
    text = report.report(tmp_path, tmp_path)
    rows = tables(text)["RL gain kept, mpc module"]
    assert rows["dense"] == "| big | dense | 0 | 25.0 ± 7.1 | 50.0 ± 14.1 | | RL gain 25.0 ± 7.1 points |"
    # seed 0: (50 - 20) / (60 - 30) = 100%; seed 1: (10 - 10) / (40 - 20) = 0%
    assert rows["bpf-rl"] == "| big | bpf-rl | 0.2 | 15.0 ± 7.1 | 30.0 ± 28.3 | s0 +100%, s1 +0% | 50 ± 71% |"
    assert rows["ptp"].endswith("| s0 +50% | 50 ± -% |")  # (35 - 20) / 30
    assert reference.gain_kept(1.0, 0.0, 2.0, 1.0) == 1.0 and math.isnan(reference.gain_kept(1.0, 0.0, 2.0, 2.0))


def test_the_link_rule():
    def group(values):
        return [{"seed": s, "module": "mpc", "eval": {"avg_improve": v}} for s, v in enumerate(values)]

    zeros = group([0, 0, 0])
    assert report.link(group([2, 2, 2]), zeros, strict=True)  # sd 0, mean 2 > 0
    assert not report.link(zeros, zeros, strict=True) and report.link(zeros, zeros, strict=False)
    assert not report.link(group([-3, -2, -4]), zeros, strict=False)  # clearly below
    assert report.link(group([-1, 2, -3]), zeros, strict=False)  # below on average, within its spread
    assert report.link(group([5]), zeros, strict=True) is None


def test_decision_arms_report_accuracy_format_and_tokens_and_old_files_read_as_mpc(tmp_path):
    for seed, accuracy in enumerate((80.0, 81.0, 79.0)):
        arm(tmp_path, "bpf-rl", 0.2, seed, accuracy, module="decision")
    dense = arm(tmp_path, "dense", 0.0, 0, 90.0, module="decision")
    summary = json.loads(dense.read_text())
    del summary["eval"]["answers_adhering"]  # as a run before the field wrote it
    dense.write_text(json.dumps(summary))
    arm(tmp_path, "bpf-rl", 0.2, 0, -30.0, old=True, error=float("nan"))
    text = report.report(tmp_path, tmp_path)
    assert text.startswith("**Study v1** (results files without a 'kind'")  # the old file is labelled
    decision = text[text.index("## Decision module") :]
    assert "Accuracy on 200 held-out decision cases per run. 46.0% of them adhere" in decision
    assert '46.0% ("adhering") or 54.0% ("not adhering")' in decision
    row = tables(decision)["big, 20%"]["bpf-rl"]
    assert "| 3 | 80.0 | 80.0 ± 1.0 | 2.00 | 90 | 30 | 50 |" in row  # 20 M removed for 10 points lost
    assert tables(decision)["big, 20%"]["dense"].endswith("| 90 | 30 | - |")
    mpc = tables(text[: text.index("## Decision module")])["big, 20%"]["bpf-rl"]
    assert "| -30.0 ± - |" in mpc and "| - | - | - | - | 100 |" in mpc  # no parsed answer: no errors
    assert (tmp_path / "study_decision_pareto.png").is_file()


def test_cascade_and_deployment_tables(tmp_path):
    verdict = "<reasoning>\nr\n</reasoning>\n<answer>\nAdhering to Human: True\n</answer>"
    answer = "<reasoning>\nr\n</reasoning>\n<answer>\nnew_mpc_params = {'v_max': 3.0}\n</answer>"
    # llama.cpp's answers to four cases: the verdict kept three times, the parameters twice.
    cases = [{"decision_text": verdict, "mpc_text": answer}, {"decision_text": verdict, "mpc_text": "</reasoning>"},
             {"decision_text": verdict, "mpc_text": answer}, {"decision_text": "True", "mpc_text": "{'v_max': 1.0"}]  # fmt: skip

    def pair(d, m, seed, score, seconds, timed_with):
        latency = seconds and {"seconds": seconds, "decision_tokens": 20.0, "mpc_tokens": 90.0,
                               "decision_seconds": 0.5, "mpc_seconds": seconds - 0.5, "cases": cases}  # fmt: skip
        if latency and timed_with:
            latency["timed_with"] = timed_with
        content = {"kind": "cascade", "decision_target": d, "mpc_target": m, "seed": seed,
                   "params": {"decision": 100e6 + 30e6 * (d == 0), "mpc": 120e6}, "eval": {"avg_improve": score},
                   "alone": {"mpc_avg_improve": 50.0, "decision_accuracy": 0.8}, "latency": latency,
                   "seconds": {"eval": 10.0}}  # fmt: skip
        (tmp_path / f"cascade-d{d:g}-m{m:g}-s{seed}.json").write_text(json.dumps(content))

    # Seed 0's pairs timed side by side; seed 1's 30%/10% alone (an older file), its 0%/0% not yet timed.
    pair(0.3, 0.1, 0, 40.0, 3.0, ["0%/0%", "30%/10%"])
    pair(0.0, 0.1, 0, 45.0, 3.6, ["0%/0%", "30%/10%"])
    pair(0.3, 0.1, 1, 44.0, 3.4, None)
    pair(0.0, 0.1, 1, 47.0, None, None)
    bench = {"file_mib": 100.0, "weights_mib": 90.0, "rss_mib": 120.0, "n_params": 1, "prefill": [100.0],
             "decode": [40.0], "decode_cpu": [42.0]}  # fmt: skip
    rows = [{**bench, "name": "x.gguf", "recipe": "dense", "target": 0.0, "align_mlp": 0, "params": 134.5e6},
            {**bench, "name": "y.gguf", "recipe": "bpf-sft-rl", "target": 0.2, "align_mlp": 0, "params": 117.5e6,
             "weights_mib": 75.0, "decode_cpu": [50.4]}]  # fmt: skip
    table = {"kind": "deploy", "module": "mpc", "seed": 0, "rows": rows, "load_average": [3.0, 4.0],
             "settings": {"n_prompt": 128, "n_gen": 64, "repetitions": 7, "threads": 1}, "seconds": {}}  # fmt: skip
    (tmp_path / "deploy-mpc-s0.json").write_text(json.dumps(table))
    text = report.report(tmp_path, tmp_path)
    assert (
        "| 30%/10% | 2 | 220.0 | 42.0 ± 2.8 | 50.0 ± 0.0 | 80.0 ± 0.0 | 20 | 90 | 3.20 ± 0.28 | 0.50 | 2.70 |"
        in text
    )
    assert (
        "| 0%/10% | 2 | 250.0 | 46.0 ± 1.4 | 50.0 ± 0.0 | 80.0 ± 0.0 | 20 | 90 | 3.60 ± - | 0.50 | 3.10 |"
        in text
    )
    seed_0 = text[text.index("Seed 0:") :]
    assert "| 0%/10% | 250.0 | 45.0 | 20 | 90 | 3.60 ± - | 0.50 | 3.10 | 75 | 50 |" in seed_0
    assert "| 30%/10% | 220.0 | 40.0 | 20 | 90 | 3.00 ± - | 0.50 | 2.50 | 75 | 50 |" in seed_0
    assert "Seed 1:" not in text
    assert "Timed alone, one run each (these compare only within a run): 30%/10% seed 1." in text
    assert (tmp_path / "study_cascade.png").is_file()
    assert "| bpf-sft-rl 20% (117.5 M, align 0) | 100.0 | 75.0 | 120 | 100 | 40.0 | 50.4 | 1.200 |" in text


def test_report_writes_its_tables_into_the_page_between_their_markers(tmp_path, capsys):
    results_dir = tmp_path / "study"
    results_dir.mkdir()
    arm(results_dir, "dense", 0.0, 0, 40.0)
    arm(results_dir, "ptp", 0.2, 0, 28.0)
    page = tmp_path / "study.md"
    page.write_text(
        "# The study\n\n<!-- study-report:mpc:begin -->\nold\n<!-- study-report:mpc:end -->\n\nFindings.\n"
    )
    argv = [
        "report",
        "--results",
        str(results_dir),
        "--figures",
        str(tmp_path / "figures"),
        "--page",
        str(page),
    ]
    cli.main(argv)
    printed = capsys.readouterr().out
    assert printed.startswith("## MPC module (AvgImprove %)\n\n### big, 20%\n")
    written = page.read_text()
    # The page's own headings hold the block's, one level down; text outside the blocks stays.
    assert written.startswith("# The study\n\n<!-- study-report:mpc:begin -->\n### MPC module (AvgImprove %)\n\n"
                              "#### big, 20%\n")  # fmt: skip
    assert "old" not in written and "| 28.0 ± - | 1.67 |" in written  # 20 M removed for 12 points lost
    assert (
        "<!-- study-report:mpc:end -->\n\nFindings.\n\n<!-- study-report:time:begin -->\n### Time" in written
    )
    cli.main(argv)
    assert page.read_text() == written  # regenerated from the same results: the same page
    cli.main([*argv, "--no-page"])
    assert page.read_text() == written and capsys.readouterr().out.startswith("## MPC module")


def test_the_plan_lists_what_is_left_in_the_issues_order_with_its_commands(tmp_path):
    results_dir, work = tmp_path / "results", tmp_path / "work"
    results_dir.mkdir()
    plain = settings.Study(results=results_dir, work=work)
    for recipe, ratio in settings.arms((0.2, 0.45)):
        results.write(plain.result("mpc", recipe, ratio, 0), {"kind": "arm", "module": "mpc", "model": plain.model,
                     "recipe": recipe, "own_seconds": {"sft": 1800.0, "rl": 1800.0}})  # fmt: skip
    (work / "mpc-dense-0-s0").mkdir(parents=True)
    (work / "mpc-dense-0-s0" / "model.safetensors").write_bytes(bytes(3 * 10**8))
    text = plan.plan(settings.Study(results=results_dir, work=work, overrides={"temperature": 0.7}), [0, 1])
    lines = text.splitlines()
    flags = f"--work {work} --results {results_dir} --set temperature=0.7"
    run = "   python benchmarks/study.py run"
    everything = "dense ptp@0.2 ptp+r@0.2 sft-stage@0.2 bpf-rl@0.2 bpf-sft-rl@0.2 ptp@0.45 ptp+r@0.45 " \
        "sft-stage@0.45 bpf-rl@0.45 bpf-sft-rl@0.45"  # fmt: skip
    assert lines[:5] == [
        "1. MPC module at 20% and 45%, every arm: 11 of 22 arms done; 11 to run (about 11.0 h for 11 of them at "
        "the measured times)",
        f"{run} --module mpc --seeds 1 --arms {everything} {flags}",
        "2. decision module at 20% and 45%, every arm: 0 of 22 arms done; 22 to run (no arm of these kinds "
        "measured yet)",
        f"{run} --module decision --seeds 0 --arms {everything} {flags}",
        f"{run} --module decision --seeds 1 --arms {everything} {flags}",
    ]
    # The cascade's models not trained above: bpf-sft-rl at 10% and 30% of both modules (45% is in part 2).
    assert lines[5] == "3. the cascade's other mpc models: 0 of 4 arms done; 4 to run (about 4.0 h for 4 of them " \
        "at the measured times)"  # fmt: skip
    assert lines[6] == f"{run} --module mpc --seeds 0 --arms bpf-sft-rl@0.1 bpf-sft-rl@0.3 {flags}"
    assert lines[8].startswith("4. the cascade's other decision models: 0 of 4 arms done")
    assert (
        lines[11]
        == "5. the cascade: 0 of 12 pairs done; 0%/0%, 10%/10%, 10%/30%, 30%/10%, 30%/30%, 45%/10% to run"
    )
    # The dense MPC model of seed 0 is not in the work folder (results from another machine): trained again first.
    assert lines[12:15] == [
        f"   first, 1 arm(s) whose results are in but whose models {work} no longer holds (about 1.0 h):",
        f"{run} --module mpc --seeds 0 --arms dense --rebuild {flags}",
        f"   python benchmarks/study.py cascade --seeds 0 1 {flags}",
    ]
    assert lines[15] == "6. MPC module at 10% and 30%, the other arms: 0 of 16 arms done; 16 to run (about 16.0 h " \
        "for 16 of them at the measured times)"  # fmt: skip
    # ptp, ptp+r and bpf-rl copy the dense arm's steps, so its lost models come first here too.
    assert lines[16:18] == [
        f"   first, 1 arm(s) whose results are in but whose models {work} no longer holds (about 1.0 h):",
        f"{run} --module mpc --seeds 0 --arms dense --rebuild {flags}",
    ]
    assert lines[18] == f"{run} --module mpc --seeds 0 --arms ptp@0.1 ptp+r@0.1 sft-stage@0.1 bpf-rl@0.1 ptp@0.3 " \
        f"ptp+r@0.3 sft-stage@0.3 bpf-rl@0.3 {flags}"  # fmt: skip
    assert lines[20:24] == [
        "7. deployment of the trained models (seed 0): mpc, decision to run",
        f"   first, 3 arm(s) whose results are in but whose models {work} no longer holds (about 3.0 h):",
        f"{run} --module mpc --seeds 0 --arms dense bpf-sft-rl@0.2 bpf-sft-rl@0.45 --rebuild {flags}",
        f"   python benchmarks/study.py deploy --modules mpc decision --seed 0 {flags}",
    ]
    assert lines[24].startswith(f"{work} holds 0.3 GB; ") and " GB free on its disk" in lines[24]
    assert len(lines) == 25


def test_a_variant_of_the_mpc_recipe_reads_another_studys_decision_models(tmp_path):
    args = cli._parser().parse_args(["plan", "--work", str(tmp_path / "decided"), "--decision-work",
                                       str(tmp_path / "study"), "--set", "decision_context=true"])  # fmt: skip
    variant = settings.Study(work=args.work, overrides=dict(args.set), decision_work=args.decision_work)
    assert (
        variant.folder("decision", "bpf-sft-rl", 0.3, 1) == tmp_path / "study" / "decision-bpf-sft-rl-0.3-s1"
    )
    assert variant.folder("mpc", "bpf-sft-rl", 0.1, 1) == tmp_path / "decided" / "mpc-bpf-sft-rl-0.1-s1"
    assert f"--decision-work {tmp_path / 'study'} --set decision_context=True" in variant.flags()
    assert variant.config("mpc", "dense", 0.0, 0).env_kwargs("eval")["decision_context"] is True
    assert "decision_context" not in variant.config("decision", "dense", 0.0, 0).env_kwargs("eval")
    assert "decision_context" not in variant.config("mpc", "dense", 0.0, 0).env_kwargs(
        "eval", module="decision"
    )


def test_bad_arms_settings_and_pairs_are_refused_by_name(capsys):
    for argv, message in (
        (["run", "--arms", "bpf-rl@1.5"], "arm 'bpf-rl@1.5'"),
        (["run", "--set", "temprature=0.7"], "unknown key 'temprature'; did you mean temperature"),
        (["run", "--set", "temperature"], "--set takes KEY=VALUE"),
        (["cascade", "--pairs", "0.3-0.1"], "pair '0.3-0.1'"),
    ):
        with pytest.raises(SystemExit):
            cli.main(argv)
        assert message in capsys.readouterr().err


# ------------------------------------------------------------------------------------- on the tiny model

TINY = dict(
    sft_steps=4, sft_batch_size=2, sft_examples=4, teacher_budget=0, rl_steps=3, rl_prompts_per_step=1,
    num_generations=2, max_completion_length=8, micro_batch_size=2, reward_workers=1, reward_duration=1.0,
    history_samples=2, prompt_style="minimal", eval_episodes=1, save_steps=2, calibration_samples=2,
    prune_layers="all", recovery_steps=2, train_track="training_ring",
)  # fmt: skip


def tiny_argv(action: str, work: Path, model: Path, *extra: str) -> list[str]:
    sets = [item for key, value in TINY.items() for item in ("--set", f"{key}={value}")]
    return [action, "--work", str(work), "--results", str(work / "results"), "--model", str(model),
            "--mlp-align", "1", "--decision-cases", "4", *sets, *extra]  # fmt: skip


def tiny_study(work: Path, model: Path):
    """The :class:`Study` that :func:`tiny_argv` gives."""
    return settings.Study(model=str(model), work=work, results=work / "results", decision_cases=4, mlp_align=1,
                       overrides=dict(TINY))  # fmt: skip


def run_arms(work: Path, model: Path, module: str, *chosen: str) -> None:
    cli.main(tiny_argv("run", work, model, "--module", module, "--seeds", "0", "--arms", *chosen))


@pytest.fixture(scope="module")
def tiny(tmp_path_factory, tiny_model_dir):
    """A study folder with the dense decision arm of seed 0, trained through the study."""
    work = tmp_path_factory.mktemp("study")
    run_arms(work, tiny_model_dir, "decision", "dense")
    return work


def steps(folder: Path) -> dict[int, dict]:
    """A stage's training-step log entries by step."""
    return {e["step"]: e for e in json.loads((folder / "log.json").read_text()) if "loss" in e}


def test_an_arm_is_summarised_once_with_what_reproduces_it(tiny, tiny_model_dir, capsys):
    plain = tiny_study(tiny, tiny_model_dir)
    path = plain.result("decision", "dense", 0.0, 0)
    summary = json.loads(path.read_text())
    assert (summary["kind"], summary["module"], summary["recipe"], summary["seed"]) == (
        "arm",
        "decision",
        "dense",
        0,
    )
    config = plain.config("decision", "dense", 0.0, 0)
    assert summary["config"] == json.loads(json.dumps(config.to_dict(), default=str))
    assert summary["config"]["preset"] == "cpu-study" and summary["config"]["eval_decision_cases"] == 4
    assert set(summary["seconds"]) == {"sft", "rl", "eval"} and min(summary["seconds"].values()) > 0
    assert summary["own_seconds"] == summary["seconds"] and summary["shared"] == {}
    assert summary["versions"]["torch"] and summary["command"]
    assert {"accuracy", "format_rate", "tokens_per_answer"} <= set(summary["eval"])
    assert "cases" not in summary["eval"]  # the answers stay in the run folder
    # Freed but for what later arms read: both models, and the last RL checkpoint (for ptp) without the optimizer.
    folder = config.folder
    assert sorted(str(p.relative_to(folder)) for p in folder.glob("*/*") if p.is_dir()) == [
        "rl/checkpoint-3", "rl/final", "sft/final"]  # fmt: skip
    assert not (folder / "rl" / "checkpoint-3" / "optimizer.pt").exists()
    assert (folder / "rl" / "checkpoint-3" / "rollouts.json").is_file()
    # A finished arm is found done; a lost summary is rebuilt from the run folder, without training again.
    before = path.read_text()
    run_arms(tiny, tiny_model_dir, "decision", "dense")
    assert f"{path.name}: done" in capsys.readouterr().out
    path.unlink()
    run_arms(tiny, tiny_model_dir, "decision", "dense")
    assert path.read_text() == before


def test_the_reference_prunes_the_dense_arms_sft_model_once_and_evaluates_it(tiny, tiny_model_dir, capsys):
    study = tiny_study(tiny, tiny_model_dir)
    cli.main(tiny_argv("reference", tiny, tiny_model_dir, "--module", "decision", "--seeds", "0", "--ratios", "0.3"))
    dense = json.loads(study.result("decision", "dense", 0.0, 0).read_text())
    sft, cut = (json.loads(reference.reference_path(study, "decision", r, 0).read_text()) for r in (0.0, 0.3))
    assert (sft["kind"], sft["ratio"], sft["pruning"]) == ("reference", 0.0, None)
    assert sft["params"] == sft["params_dense"] == dense["params"]  # the SFT model itself
    assert cut["params"] < cut["params_dense"] and cut["pruning"]["prune/ratio"] == pytest.approx(0.3, abs=0.05)
    assert {"accuracy", "format_rate"} <= set(cut["eval"]) and cut["source"].endswith("sft/final")
    cli.main(tiny_argv("reference", tiny, tiny_model_dir, "--module", "decision", "--seeds", "0", "--ratios", "0.3"))
    assert capsys.readouterr().out.count(": done") == 2
    cli.main(tiny_argv("reference", tiny, tiny_model_dir, "--module", "decision", "--seeds", "5", "--ratios", "0.3"))
    assert "needs the dense arm's SFT model" in capsys.readouterr().out  # seed 5 has no dense arm


def test_ptp_resumes_from_the_dense_arms_rl_checkpoint_exactly_and_ptp_r_from_ptp_after_a_stop(
    tiny, tiny_model_dir, tmp_path
):
    from bpf_train.config import resolve
    from bpf_train.run import prepare_folder, run

    plain = tiny_study(tiny, tiny_model_dir)
    dense = plain.folder("decision", "dense", 0.0, 0)
    config = plain.config("decision", "ptp", 0.3, 0)
    ptp = config.folder
    prepare_folder(config)
    cut_off = ptp / "rl.partial" / "checkpoint-3"  # a copy that was stopped half-way
    cut_off.mkdir(parents=True)
    (cut_off / "model.safetensors").write_bytes(b"half")
    run_arms(tiny, tiny_model_dir, "decision", "ptp@0.3")
    assert not (ptp / "rl.partial").exists()
    summary = json.loads(plain.result("decision", "ptp", 0.3, 0).read_text())
    assert {stage: (s["from"], s["steps"]) for stage, s in summary["shared"].items()} == {
        "sft": (dense.name, 4),
        "rl": (dense.name, 3),
    }
    assert summary["own_seconds"]["sft"] == 0 and summary["own_seconds"]["rl"] < summary["seconds"]["rl"]
    assert steps(ptp / "rl") == steps(dense / "rl")  # every RL step taken, none recomputed
    assert [e["prune/target"] for e in json.loads((ptp / "rl" / "log.json").read_text()) if "prune/target" in e] \
        == [0.3]  # fmt: skip
    assert summary["params"] < json.loads(plain.result("decision", "dense", 0.0, 0).read_text())["params"]
    assert not (ptp / "sft" / "final").exists() and (ptp / "rl" / "final").is_dir()  # ptp+r reads it
    # The same arm trained alone, in a folder of its own, ends with the same pruned model.
    alone = resolve(overrides={**config.to_dict(), "run_dir": str(tmp_path / "alone")})
    run(alone, until="rl")
    assert_same_model(ptp / "rl" / "final", tmp_path / "alone" / "rl" / "final")

    # ptp+r stopped after its RL stage (copied from ptp's): the study goes on with the recovery.
    config = plain.config("decision", "ptp+r", 0.3, 0)
    prepare_folder(config)
    arms.share(plain, config)
    run(config, until="rl")
    assert not (config.folder / "recovery").exists()
    run_arms(tiny, tiny_model_dir, "decision", "ptp+r@0.3")
    summary = json.loads(plain.result("decision", "ptp+r", 0.3, 0).read_text())
    assert summary["shared"]["rl"]["from"] == ptp.name and summary["shared"]["sft"]["from"] == dense.name
    assert summary["own_seconds"]["sft"] == summary["own_seconds"]["rl"] == 0
    assert summary["own_seconds"]["recovery"] > 0 and sorted(steps(config.folder / "recovery")) == [1, 2]
    # Nothing reads ptp+r's models, nor (now) ptp's: freed; the answers stay in results.json.
    assert not list(config.folder.glob("*/final")) and not (ptp / "rl" / "final").exists()
    assert len(json.loads((config.folder / "results.json").read_text())["eval"]["cases"]) == 4


def test_an_arm_sharing_a_lost_dense_arms_steps_names_the_rebuild_first(tmp_path, tiny_model_dir):
    plain = tiny_study(tmp_path, tiny_model_dir)
    results.write(plain.result("mpc", "dense", 0.0, 0), {"kind": "arm"})  # committed, from another machine
    ptp = plain.folder("mpc", "ptp", 0.3, 0)
    with pytest.raises(SystemExit, match=rf"{ptp.name} shares the dense arm's steps, but {tmp_path} no longer "
                       r"holds its models; train them again first: .* run --module mpc --seeds 0 --arms dense "
                       r"--rebuild"):  # fmt: skip
        run_arms(tmp_path, tiny_model_dir, "mpc", "ptp@0.3")
    assert not ptp.exists()  # nothing trained
    # A dense arm trained again serves bpf-rl and ptp+r once its SFT stage is done; ptp waits for its RL model.
    (plain.folder("mpc", "dense", 0.0, 0) / "sft" / "final").mkdir(parents=True)
    assert not arms.lacks_shared_models(plain, "mpc", "bpf-rl", 0)
    assert not arms.lacks_shared_models(plain, "mpc", "ptp+r", 0)
    assert arms.lacks_shared_models(plain, "mpc", "ptp", 0)


def assert_same_model(actual_dir, expected_dir):
    """Same (pruned) shapes and the same weights within 1e-5."""
    expected, actual = load_pruned(expected_dir).state_dict(), load_pruned(actual_dir).state_dict()
    assert {k: v.shape for k, v in actual.items()} == {k: v.shape for k, v in expected.items()}
    for name, tensor in expected.items():
        torch.testing.assert_close(actual[name], tensor, atol=1e-5, rtol=1e-5, msg=name)


@pytest.mark.slow
def test_cascade_and_deployment_of_the_trained_models(tiny, tiny_model_dir, capsys):
    work = tiny
    run_arms(work, tiny_model_dir, "decision", "bpf-sft-rl@0.3")
    run_arms(work, tiny_model_dir, "mpc", "dense")
    plain = tiny_study(work, tiny_model_dir)
    argv = tiny_argv("cascade", work, tiny_model_dir, "--pairs", "0/0", "0.3/0", "--seeds", "0",
                     "--latency-cases", "2")  # fmt: skip
    # The MPC model's folder is lost (its results are in, from another machine): the cascade says how to
    # train it again, and --rebuild does, keeping the results file and scoring the same.
    shutil.rmtree(plain.folder("mpc", "dense", 0.0, 0))
    committed = plain.result("mpc", "dense", 0.0, 0).read_text()
    capsys.readouterr()
    cli.main(argv)
    printed = capsys.readouterr().out
    assert f"{work} no longer holds the models of mpc dense; train them again with: python benchmarks/study.py " \
        "run --module mpc --seeds 0 --arms dense --rebuild --model" in printed  # fmt: skip
    assert not cascade.cascade_result(plain, 0, 0, 0).exists()
    run_arms(work, tiny_model_dir, "mpc", "dense", "--rebuild")
    printed = capsys.readouterr().out
    score = json.loads(committed)["eval"]["avg_improve"]
    assert f"mpc-dense-0-s0: models trained again; scores {score:.1f} now, {score:.1f} in" in printed
    assert plain.result("mpc", "dense", 0.0, 0).read_text() == committed
    run_arms(work, tiny_model_dir, "mpc", "dense", "--rebuild")  # now found done
    assert "mpc-dense-0-s0.json: done" in capsys.readouterr().out
    cli.main(argv)
    cli.main(tiny_argv("deploy", work, tiny_model_dir, "--modules", "decision", "--ratios", "0.3",
                         "--align-mlp", "0", "--repetitions", "1", "--n-prompt", "8", "--n-gen", "4"))  # fmt: skip
    pair = json.loads(cascade.cascade_result(plain, 0.3, 0.0, 0).read_text())
    assert pair["runs"] == {"decision": plain.folder("decision", "bpf-sft-rl", 0.3, 0).name,
                            "mpc": plain.folder("mpc", "dense", 0.0, 0).name}  # fmt: skip
    assert math.isfinite(pair["eval"]["avg_improve"]) and pair["eval"]["decision_tokens"] > 0
    assert len(pair["latency"]["cases"]) == 2 and pair["latency"]["seconds"] > 0
    assert pair["latency"]["timed_with"] == ["0%/0%", "30%/0%"]  # one run, side by side
    case = pair["latency"]["cases"][0]
    assert case["mpc_prompt_tokens"] > 0 and case["seconds"] == pytest.approx(
        case["decision_seconds"] + case["mpc_seconds"]
    )
    assert (
        pair["params"]["decision"]
        < json.loads(cascade.cascade_result(plain, 0, 0, 0).read_text())["params"]["decision"]
    )
    table = json.loads(deploy.deploy_result(plain, "decision", 0).read_text())
    assert [(r["recipe"], r["target"]) for r in table["rows"]] == [("dense", 0.0), ("bpf-sft-rl", 0.3)]
    assert table["rows"][1]["weights_mib"] < table["rows"][0]["weights_mib"]
    text = report.report(work / "results", work / "figures")
    assert "## The cascade" in text and "## Deployment of the trained models" in text
    assert "| 30%/0% | 1 |" in text
    # Done parts are skipped on a second call.
    before = cascade.cascade_result(plain, 0.3, 0.0, 0).read_text()
    cli.main(argv)
    assert cascade.cascade_result(plain, 0.3, 0.0, 0).read_text() == before


@pytest.mark.slow
def test_an_f32_export_answers_what_the_trained_model_answers(tiny, tiny_model_dir, tmp_path):
    def fidelity(*argv: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, str(QUANT_FIDELITY), *argv], capture_output=True, text=True)

    run = tiny_study(tiny, tiny_model_dir).folder("decision", "dense", 0.0, 0)
    refused = fidelity(str(tmp_path))
    assert refused.returncode != 0
    assert "not a bpf-train run folder (no config.yaml)" in refused.stderr
    done = fidelity(
        str(run), "--quants", "F32", "--cases", "3", "--gguf", str(tmp_path), "--results", str(tmp_path)
    )
    assert done.returncode == 0, done.stderr
    result = json.loads((tmp_path / f"{run.name}.json").read_text())
    assert [row["export"] for row in result["rows"]] == ["transformers fp32", "F32 align 0"]
    assert result["answers"]["F32 align 0"] == result["answers"]["transformers fp32"]
    assert result["rows"][1]["same"] == 3 and result["versions"]["llama-cpp-python"] != "not installed"
    assert f"| {run.name} | F32 align 0 | 3/3 |" in done.stdout
