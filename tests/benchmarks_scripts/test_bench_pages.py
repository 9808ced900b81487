"""The benchmark scripts render their saved measurements into their docs pages: each table is tested against
the format the page shows, and --from-results rewrites a page from saved results without changing anything else."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest

import bench_decode
import bench_lm_head
import bench_prune
import bench_results
import bench_sim
import prompt_tokens
import quant_choice
import speed_reading

# ------------------------------------------------------------------------------------------ fixtures
SIM = {
    "track": "grand_tour", "steps": 400, "repeats": 5, "horizon": 40, "racing_line_m": 82.3, "lap_s": 16.9,
    "mpc_step": {
        "inactive": {"params": {}, "mpc_ms": {"median": 0.4951, "p95": 0.6362, "max": 1.2},
                     "fused_ms": {"median": 0.3, "p95": 0.4}, "limit_active": 0.0},
        "active": {"params": {"alat_max": 3.0}, "mpc_ms": {"median": 0.6109, "p95": 0.8791, "max": 1.9},
                   "fused_ms": {"median": 0.4, "p95": 0.6}, "limit_active": 0.9125},
    },
    "real_time_factor": 110.2,
    "ipopt": {"inactive": {"params": {}, "max_dn_m": 0.0104, "max_dv_mps": 0.0171},
              "active": {"params": {"alat_max": 3.0}, "max_dn_m": 0.0081, "max_dv_mps": 0.1849}},
    "reward_seconds": {"centerline": 0.36, "refvel": 0.3, "reverse": 0.25, "smooth": 0.27},
}  # fmt: skip
SIM_TABLE = """\
| | median | p95 | target |
|---|---|---|---|
| MPC step, lateral-acceleration limit inactive | 0.495 ms | 0.636 ms | 0.5 / 1.5 ms |
| MPC step, limit active (`alat_max` 3, active in 91% of steps) | 0.611 ms | 0.879 ms | 0.5 / 1.5 ms |
| closed-loop real-time factor (a lap, fused rollout) | 110x | | >= 100x |
| RTI vs ipopt over a lap, defaults | 1.0 cm in n, 0.017 m/s in v | | 10 cm, 0.1 m/s |
| RTI vs ipopt over a lap, limit active | 0.8 cm in n, 0.185 m/s in v | | 10 cm, 0.1 m/s |"""

PERPLEXITY = {
    ("none", "uniform"): 32.88, ("none", "sensitivity"): 32.69, ("none", "global"): 34.94,
    ("query_heads", "uniform"): 61.86, ("query_heads", "sensitivity"): 61.93, ("query_heads", "global"): 35.23,
    ("kv_groups", "uniform"): 53.89, ("kv_groups", "sensitivity"): 44.79, ("kv_groups", "global"): 35.07,
}  # fmt: skip
UNIFORM_REMOVED = {
    "none": {"mlp": 410},
    "query_heads": {"query": 3, "mlp": 282},
    "kv_groups": {"attention": 1, "mlp": 239},
}


def quality(
    settings=PERPLEXITY, torch_pruning=(("mlp-uniform", 32.88, 15.3), ("uniform", 61.86, 18.0))
) -> dict:
    """A quality run's record: ``settings`` maps (attention, allocation) to perplexity; ``torch_pruning`` holds
    (setting, perplexity, seconds)."""
    rows = [
        {"attention": attention, "allocation": allocation, "ratio": 0.2, "params": 110_000_000,
         "seconds": 10.4, "perplexity": ppl,
         "removed": {str(layer): UNIFORM_REMOVED[attention] for layer in (4, 5)} if allocation == "uniform" else {}}
        for (attention, allocation), ppl in settings.items()
    ]  # fmt: skip
    return {
        "ratio": 0.2, "samples": 8, "seq_len": 128, "held_out": 30, "threads": 1, "default": ["none", "uniform"],
        "dense": {"params": 134_515_008, "perplexity": 26.63, "mlp_channels": 1536, "query_heads": 9, "kv_groups": 3},
        "bpf_prune": rows, "torch_pruning_version": "1.6.1",
        "torch_pruning": [{"setting": s, "ratio_of_all": 0.13, "params": 110_000_000, "seconds": seconds,
                           "perplexity": ppl, "channels": [410, 410]} for s, ppl, seconds in torch_pruning],
    }  # fmt: skip


QUALITY_TABLE = """\
| attention | uniform | sensitivity | global |
|---|---|---|---|
| `none` (MLP channels only: 410 of 1536 per layer under uniform) | **32.88 (1.235x)** | 32.69 (1.228x) | 34.94 (1.312x) |
| `query_heads` (uniform: 3 of 9 query heads + 282 channels per layer) | 61.86 (2.323x) | 61.93 (2.326x) | 35.23 (1.323x) |
| `kv_groups` (uniform: 1 of 3 KV groups + 239 channels per layer) | 53.89 (2.024x) | 44.79 (1.682x) | 35.07 (1.317x) |"""
TORCH_PRUNING_TABLE = """\
| pruner, 20% of the prunable parameters | perplexity | score + surgery |
|---|---:|---:|
| bpf_prune default (`none`, `uniform`) | **32.88 (1.235x)** | **10.4 s** |
| Torch-Pruning, MLP channels, uniform (its best) | 32.88 (1.235x) | 15.3 s |
| Torch-Pruning, one query head per KV group + MLP channels | 61.86 (2.323x) | 18.0 s |"""

DECODE = {
    "model": "embedded:smollm2-135m-instruct", "params": 134_515_008, "threads": 2, "rows": 4, "tokens": 82,
    "repeats": 3, "prompt_tokens": 267, "weight": [1536, 576],
    "gemm": [{"rows": 4, "plain_us": 480.2, "skinny_us": 222.4, "stored_transposed_us": 650.1}],
    "generation": [{"variant": "generate", "seconds": 14.26, "same_tokens": True},
                   {"variant": "+ shared prefill", "seconds": 12.44, "same_tokens": True},
                   {"variant": "+ fast decoding", "seconds": 7.90, "same_tokens": False}],
}  # fmt: skip
DECODE_TABLES = """\
`embedded:smollm2-135m-instruct`, 134.5 M parameters, 2 threads; lower quartile of 3 runs.

A 1536 x 576 weight (the MLP up-projection), microseconds per product:

| rows | `x @ W.T` | `(W @ x.T).T` | ratio | `x` stored transposed |
|---:|---:|---:|---:|---:|
| 4 | 480 us | 222 us | 2.16 | 650 us |

| one group: 4 rows x 82 tokens, a 267-token prompt | seconds | ms per token | same tokens |
|---|---:|---:|---|
| plain `generate` | 14.26 | 174 | yes |
| + shared prompt prefill | 12.44 | 152 | yes |
| + fast decoding | 7.90 | 96 | **no** |"""

LM_HEAD = {
    "model": "embedded:smollm2-135m-instruct", "params": 134_515_008, "threads": 2, "rows": 4, "tokens": 82,
    "repeats": 3,
    "batches": [{"batch": "GRPO group", "width": 349, "prompt_read_once": True, "every_position_s": 8.56,
                 "labelled_only_s": 4.71, "max_abs_log_prob_difference": 2.4e-6},
                {"batch": "SFT micro-batch", "width": 356, "prompt_read_once": False, "every_position_s": 15.15,
                 "labelled_only_s": 11.16, "max_abs_log_prob_difference": 3.1e-6}],
}  # fmt: skip
LM_HEAD_TABLE = """\
`embedded:smollm2-135m-instruct`, 134.5 M parameters, 2 threads; forward and backward through TRL's fused LM \
head, 4 rows with 82 labelled answer tokens each; lower quartile of 3 runs.

| batch | every position | labelled only | ratio | largest log-probability difference |
|---|---:|---:|---:|---:|
| GRPO group (4 x 349 tokens, the prompt read once) | 8.56 s | 4.71 s | 1.82 | 2.4e-06 |
| SFT micro-batch (4 x 356 tokens) | 15.15 s | 11.16 s | 1.36 | 3.1e-06 |"""


# ------------------------------------------------------------------------------------------ rendering
def test_bench_sim_renders_the_page_table():
    assert bench_sim.page_table(SIM) == SIM_TABLE


def _export_row(quant, embedding, mib, delta, same_as=None, delta_se=2.5):
    return {"quant": quant, "align_mlp": 0, "imatrix": "none", "embedding_type": embedding, "file": f"{quant}-{embedding}.gguf",
            "file_mib": mib, "same_as": same_as, "score": 56.0 + delta, "delta": delta, "delta_se": delta_se,
            "format_rate": 1.0,
            "tokens_per_answer": 134.0, "decode_tok_cpu_s": 70.0, "same_answers": "3/40"}  # fmt: skip


def test_quant_choice_picks_the_smallest_file_within_the_tolerance_and_marks_it():
    rows = [_export_row("Q8_0", "default", 138.1, -2.1), _export_row("Q8_0", "F16", 160.0, -1.0),
            _export_row("Q5_K_M", "default", 106.9, -13.8), _export_row("F16", "default", 270.0, 0.0)]  # fmt: skip
    assert quant_choice.choose(rows, 2.0, 1.0)["file"] == "Q8_0-F16.gguf"
    assert quant_choice.choose(rows, 0.5, 1.0)["file"] == "F16-default.gguf"
    assert quant_choice.choose(rows, 2.0, 0.0) is None  # no fp32 answer keeps the format: nothing to keep
    result = {"run": "r", "module": "mpc", "score_name": "AvgImprove", "fp32": 56.0, "fp32_format_rate": 1.0,
              "tolerance": 2.0, "rows": rows, "chosen": quant_choice.choose(rows, 2.0, 1.0), "command": "c"}  # fmt: skip
    table = quant_choice.table(result)
    assert "| Q8_0 **(chosen)** | 0 | none | F16 | 160.0 | 70.0 | +55.0 | -1.0 ± 2.5 | 100.0% | 134.0 | 3/40 |" in table
    assert table.endswith("Smallest file within 2.0 points of fp32: Q8_0-F16.gguf (160.0 MiB).")
    del rows[0]["embedding_type"], rows[0]["delta_se"]  # a result written before either was measured
    assert "| Q8_0 | 0 | none | default | 138.1 | 70.0 | +53.9 | -2.1 | 100.0% |" in quant_choice.table(result)


def test_quant_choice_names_a_run_with_its_study_so_that_two_studies_arms_do_not_share_files():
    assert quant_choice.label(Path("runs/study-rl/mpc-dense-0-s0")) == "study-rl-mpc-dense-0-s0"
    assert quant_choice.label(Path("runs/study/mpc-dense-0-s0")) == "study-mpc-dense-0-s0"


def test_prompt_tokens_renders_styles_by_history_and_what_the_decision_context_adds():
    rows = [
        {
            "module": module,
            "history_rows": count,
            "tokens": {"full": base + count, "minimal": base // 4 + count},
        }
        for module, base in (("mpc", 1000), ("mpc, decision_context", 1100), ("decision", 500))
        for count in (3, 10)
    ]
    results = {"styles": ["full", "minimal"], "rows": rows}
    assert prompt_tokens.page_table(results) == (
        "| `prompt_style` | 3 history rows | 10 history rows |\n|---|---:|---:|\n"
        "| `full` (RobotxR1's) | 1003 | 1010 |\n| `minimal` | 253 | 260 |\n\n"
        "`decision_context=True` adds 25 to 100 tokens."
    )
    assert "| decision | 10 | 510 | 135 |" in prompt_tokens.full_table(results)


def test_bench_prune_renders_every_setting_and_the_torch_pruning_comparison():
    assert bench_prune.quality_blocks(quality()) == {
        "bench_prune:quality": QUALITY_TABLE,
        "bench_prune:torch-pruning": TORCH_PRUNING_TABLE,
    }


def test_bench_prune_marks_settings_not_run_and_leaves_out_a_comparison_without_torch_pruning():
    run = quality({("none", "uniform"): 32.88, ("kv_groups", "global"): 35.07}, torch_pruning=())
    blocks = bench_prune.quality_blocks(run)
    assert list(blocks) == ["bench_prune:quality"]
    table = blocks["bench_prune:quality"].splitlines()
    assert table[3] == "| `query_heads` | not run | not run | not run |"
    assert table[4] == "| `kv_groups` | not run | not run | 35.07 (1.317x) |"
    assert "Torch-Pruning is not installed" in bench_prune.quality_verdict(run)


def test_bench_prune_verdict_compares_the_default_with_torch_prunings_best():
    verdict = bench_prune.quality_verdict(quality())
    assert "perplexity 1.235x dense (target <= 1.3)" in verdict
    assert "best Torch-Pruning setting (mlp-uniform)" in verdict and "= 0.68 (target <= 0.5)" in verdict


def test_bench_decode_renders_the_layouts_and_the_generation():
    assert bench_decode.page_tables(DECODE) == DECODE_TABLES


def test_bench_lm_head_renders_both_batches():
    assert bench_lm_head.page_table(LM_HEAD) == LM_HEAD_TABLE


# ------------------------------------------------------------------------------------------ --from-results
SCRIPTS = {
    "bench_sim": (bench_sim, "env/bench_sim.json", "env.md", SIM),
    "prompt_tokens": (prompt_tokens, "env/prompt_tokens.json", "env.md", None),
    "bench_prune": (bench_prune, "pruning/quality.json", "pruning.md", quality()),
    "bench_decode": (bench_decode, "performance/bench_decode.json", "performance.md", DECODE),
    "bench_lm_head": (bench_lm_head, "performance/bench_lm_head.json", "performance.md", LM_HEAD),
}
"""script -> (module, its results file under benchmarks/results, its page under docs, a stand-in record for
when no results are committed yet (None: they always are))."""


def outside_blocks(text: str) -> str:
    """``text`` with every generated block emptied."""
    return re.sub(r"(<!-- (\S+):begin -->).*?(<!-- \2:end -->)", r"\1\3", text, flags=re.DOTALL)


@pytest.mark.parametrize("name", list(SCRIPTS))
def test_from_results_rewrites_only_the_blocks_and_committed_results_leave_the_page_unchanged(name, tmp_path):
    module, results, page_name, stand_in = SCRIPTS[name]
    committed = bench_results.RESULTS / results
    record = json.loads(committed.read_text()) if committed.is_file() or stand_in is None else stand_in
    saved = tmp_path / "results" / results
    saved.parent.mkdir(parents=True)
    saved.write_text(json.dumps(record))
    page = tmp_path / page_name
    shutil.copy(bench_results.DOCS / page_name, page)
    before = page.read_text()
    argv = [
        "--from-results",
        "--results",
        str(saved.parent if name == "bench_prune" else saved),
        "--page",
        str(page),
    ]
    module.main(argv)
    once = page.read_text()
    if committed.is_file():
        assert once == before
    assert outside_blocks(once) == outside_blocks(before)
    module.main(argv)
    assert page.read_text() == once


def test_save_records_the_command_and_versions_beside_the_measurement(tmp_path, monkeypatch):
    monkeypatch.setattr("sys.argv", ["benchmarks/bench_sim.py", "--steps", "10"])
    record = bench_results.save(tmp_path / "env" / "bench_sim.json", {"real_time_factor": 110.0})
    assert json.loads((tmp_path / "env" / "bench_sim.json").read_text()) == record
    assert record["real_time_factor"] == 110.0
    assert record["command"] == "python benchmarks/bench_sim.py --steps 10"
    assert record["versions"]["torch"] and {"load_average", "date"} <= set(record)


def test_no_page_prints_and_leaves_the_page(tmp_path, capsys):
    page = tmp_path / "env.md"
    page.write_text("intro\n")
    prompt_tokens.main(["--from-results", "--no-page", "--page", str(page)])
    assert page.read_text() == "intro\n"
    assert "| `minimal` |" in capsys.readouterr().out


def test_from_results_without_saved_results_says_what_to_run(tmp_path):
    with pytest.raises(
        SystemExit, match=r"missing\.json: no saved results; run the script without --from-results"
    ):
        bench_sim.main(
            ["--from-results", "--results", str(tmp_path / "missing.json"), "--page", str(tmp_path / "p.md")]
        )


def test_bench_prune_from_results_is_for_quality_only(tmp_path, capsys):
    with pytest.raises(SystemExit):
        bench_prune.main(["memory", "--from-results", "--results", str(tmp_path)])
    assert "--from-results writes quality's tables" in capsys.readouterr().err


def test_speed_reading_counts_the_speeds_named_against_the_speed_now_and_the_unclipped_target():
    speeds = {
        "now": [5.0, 4.0, 7.0, 3.0], "target": [3.75, 4.0, 6.0, 2.0], "named": [5.0, 4.0, 7.0, None],
        "worked": [False, True, False, False],
    }  # fmt: skip
    summary = speed_reading.summary(speeds)
    assert summary["name_a_speed"] == 3 and summary["worked"] == 1 and summary["unclipped"] == 2
    assert summary["named_now"] == 1.0 and summary["named_target"] == 0.5  # 6.0 is the clip's, not counted
    row = speed_reading.markdown([{"run": "runs/r", "split": "eval", "summary": summary}], "cmd").splitlines()[2]
    assert row.startswith("| runs/r | eval | 3/4 | 1/4 | 100% | 50% of 2 | 1.00 |")
    with pytest.raises(SystemExit, match="1 of 2 answers name a speed: nothing to compare"):
        speed_reading.summary({"now": [1.0, 2.0], "target": [1.0, 2.0], "named": [1.0, None], "worked": [0, 0]})
