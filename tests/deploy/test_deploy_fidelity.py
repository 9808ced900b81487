"""Deployed fidelity: a run's GGUF export scored on the run's own evaluation, beside the fp32 result."""

from __future__ import annotations

import json

import pytest
from deploy_models import tiny_run

from bpf_train.cli import main
from bpf_train.deploy.fidelity import format_fidelity_table


@pytest.mark.parametrize("module", ["mpc", "decision"])
def test_an_f32_export_scores_what_the_fp32_model_scores(module, smol_tokenizer, tmp_path, capsys):
    run = tiny_run(tmp_path / module, smol_tokenizer, module)
    assert main(["eval", str(run)]) == 0
    fp32 = json.loads((run / "results.json").read_text())["eval"]
    gguf = tmp_path / "model-f32.gguf"
    assert main(["export", str(run), "--quant", "F32", "--align-mlp", "0", "--output", str(gguf)]) == 0
    assert "eval_gguf" not in json.loads((run / "results.json").read_text()), "export evaluates only with --eval"
    # An F32 KV cache: llama.cpp's F16 one rounds enough to turn this random model's greedy answers.
    assert main(["eval", str(run), "--gguf", str(gguf), "--exact-kv"]) == 0
    results = json.loads((run / "results.json").read_text())
    assert results["eval"] == fp32, "the fp32 evaluation stays as it was"
    deployed = results["eval_gguf"]["model-f32.gguf@f32-kv"]  # kept beside the default F16 KV cache's
    rows = "episodes" if module == "mpc" else "cases"
    # Random answers hold lone bytes of UTF-8 characters: transformers writes U+FFFD for one, llama.cpp nothing.
    assert [r["answer"] for r in deployed[rows]] == [r["answer"].replace("\ufffd", "") for r in fp32[rows]]
    keys = ("avg_improve", "parse_rate") if module == "mpc" else ("accuracy", "format_rate", "answers_adhering")
    for key in (*keys, "tokens_per_answer"):
        assert deployed[key] == fp32[key], key
    assert deployed["tokens_per_answer"] > 1 and deployed["file"] == str(gguf)
    table = format_fidelity_table(run, ["model-f32.gguf@f32-kv"])
    assert "| model-f32.gguf@f32-kv |" in table and "| +0.0 ± 0.0 |" in table  # the same answers: no difference at all


def test_export_with_eval_and_bench_with_the_run_show_the_deployed_score(smol_tokenizer, tmp_path, capsys):
    run = tiny_run(tmp_path / "run", smol_tokenizer, "mpc")
    gguf = tmp_path / "q8.gguf"
    assert main(["export", str(run), "--quant", "Q8_0", "--output", str(gguf), "--eval"]) == 0
    results = json.loads((run / "results.json").read_text())
    assert "eval" not in results and set(results["eval_gguf"]) == {"q8.gguf"}
    capsys.readouterr()
    args = ["--n-prompt", "8", "--n-gen", "4", "--repetitions", "1"]
    assert main(["bench", str(gguf), "--run", str(run), *args]) == 0
    header, _, row = capsys.readouterr().out.strip().splitlines()[-3:]
    assert header.endswith("| AvgImprove | vs fp32 (points) | format kept | tokens/answer |")
    score = results["eval_gguf"]["q8.gguf"]["avg_improve"]
    assert row.startswith("| q8.gguf |") and f"| {score:+.1f} | n/a |" in row  # no fp32 evaluation to compare


def test_bad_requests_name_what_is_wrong(smol_tokenizer, tmp_path, capsys):
    run = tiny_run(tmp_path / "run", smol_tokenizer, "mpc")
    assert main(["eval", str(run), "--gguf", str(tmp_path / "missing.gguf")]) == 2
    assert "missing.gguf does not exist" in capsys.readouterr().err
    assert main(["eval", str(run), "--gguf", "x.gguf", "--decision-run", str(run)]) == 2
    assert "takes no --decision-run" in capsys.readouterr().err
    folder = run / "sft" / "final"
    assert main(["export", str(folder), "--quant", "F16", "--output", str(tmp_path / "m.gguf"), "--eval"]) == 2
    assert "--eval needs a run folder" in capsys.readouterr().err
