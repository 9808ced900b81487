"""The deployment functions end to end on tiny models: export from a saved pruned folder, quantization,
benchmark and cascade latency, all on the real llama.cpp."""

from __future__ import annotations

from contextlib import ExitStack

import numpy as np
import pytest
from deploy_models import PROMPT, exact_runner, hf_logits, prune, tiny_model

from bpf_prune.export import export_gguf
from bpf_train.deploy import (
    BenchConfig,
    CascadeCase,
    CascadePair,
    ExportConfig,
    LlamaCppRunner,
    bench,
    cascade_rows,
    export_model,
    export_once,
    format_bench_table,
    format_cascade_table,
    run_cascade,
    run_cascades,
)


@pytest.fixture(scope="module")
def pruned_folder(smol_tokenizer, tmp_path_factory):
    """A per-layer pruned Qwen2 saved with save_pretrained (config.bpf_layer_sizes), and the model itself."""
    model = prune(tiny_model("qwen2"), smol_tokenizer, ratio=0.4, allocation="global", layers="all")
    assert hasattr(model.config, "bpf_layer_sizes")
    folder = tmp_path_factory.mktemp("pruned")
    model.save_pretrained(folder)
    smol_tokenizer.save_pretrained(folder)
    return folder, model


def test_export_command_from_saved_pruned_folder(pruned_folder, smol_tokenizer, tmp_path):
    folder, model = pruned_folder
    f16 = export_model(
        ExportConfig(model=str(folder), output=str(tmp_path / "f16.gguf"), quant="F16", align_mlp=32)
    )
    assert f16.quantized is None and f16.export.arch == "deci"
    ids = smol_tokenizer.encode(PROMPT)
    with exact_runner(f16.path) as runner:
        got, want = runner.logits(ids), hf_logits(model, ids)
    assert np.abs(got - want).max() <= 1e-2 * np.abs(want).max()

    q = export_model(ExportConfig(model=str(folder), output=str(tmp_path / "q5.gguf"), quant="Q5_K_M"))
    assert q.path.stat().st_size < 0.7 * f16.path.stat().st_size
    assert set(q.quantized.type_counts()) <= {"F32", "Q5_K", "Q6_K", "Q5_1", "Q8_0"}
    assert not list(tmp_path.glob(".export-*")), "the F16 scratch file is removed"
    assert "Q5_K_M" in q.summary() and "fell back from k-quants" in q.summary()


def test_export_once_reuses_a_complete_file_and_redoes_a_cut_off_one(pruned_folder, tmp_path):
    folder, _ = pruned_folder
    config = ExportConfig(model=str(folder), output=str(tmp_path / "m.gguf"), quant="F16")
    (tmp_path / "m.gguf.partial").write_bytes(b"cut off")
    path = export_once(config)
    assert path == tmp_path / "m.gguf" and not (tmp_path / "m.gguf.partial").exists()
    written = path.stat().st_mtime_ns
    assert export_once(config) == path and path.stat().st_mtime_ns == written


@pytest.mark.parametrize("qtype", ["Q8_0", "Q4_K_M"])
def test_quantized_models_run(qtype, smol_tokenizer, tmp_path):
    model = tiny_model("llama", hidden_size=256, head_dim=64, intermediate_size=256, num_hidden_layers=2)
    result = export_model(ExportConfig(output=str(tmp_path / "q.gguf"), quant=qtype), model, smol_tokenizer)
    assert result.quantized.fallbacks == {}
    ids = smol_tokenizer.encode(PROMPT)
    with LlamaCppRunner(result.path, n_ctx=64, threads=1) as runner:
        assert len(runner.greedy(ids, 4)) == 4


def test_embedding_type_overrides_the_quant_types_choice_for_the_embedding_alone(smol_tokenizer, tmp_path):
    model = tiny_model("llama", hidden_size=256, head_dim=64, intermediate_size=256, num_hidden_layers=2)
    plain, kept = (
        export_model(config, model, smol_tokenizer).quantized.tensor_types
        for config in (
            ExportConfig(output=str(tmp_path / "plain.gguf"), quant="Q4_K_M"),
            ExportConfig(output=str(tmp_path / "kept.gguf"), quant="Q4_K_M", embedding_type="F16"),
        )
    )
    assert plain["token_embd.weight"] != "F16" and kept["token_embd.weight"] == "F16"
    assert {n: t for n, t in kept.items() if n != "token_embd.weight"} == {
        n: t for n, t in plain.items() if n != "token_embd.weight"
    }
    with pytest.raises(ValueError, match="unknown tensor type 'F12'; for example F32, F16"):
        export_model(ExportConfig(output=str(tmp_path / "x.gguf"), quant="Q8_0", embedding_type="F12"), model,
                     smol_tokenizer)  # fmt: skip
    with pytest.raises(ValueError, match="--embedding-type sets a quantizer's rounding; a F16 export rounds"):
        export_model(ExportConfig(output=str(tmp_path / "x.gguf"), quant="F16", embedding_type="F16"), model,
                     smol_tokenizer)  # fmt: skip
    assert not (tmp_path / "x.gguf").exists()


def test_bench_reports_sizes_and_medians(smol_tokenizer, tmp_path):
    dense = export_gguf(tiny_model("llama"), smol_tokenizer, tmp_path / "dense.gguf", align_mlp=0)
    small = export_gguf(
        tiny_model("llama", intermediate_size=32), smol_tokenizer, tmp_path / "small.gguf", align_mlp=0
    )
    config = BenchConfig(
        models=[str(dense.path), str(small.path)], n_prompt=16, n_gen=8, repetitions=3, threads=1
    )
    results = bench(config)
    assert [r.name for r in results] == ["dense.gguf", "small.gguf"]
    for r in results:
        assert len(r.prefill) == len(r.decode) == 3 and r.prefill_tok_s > 0 and r.decode_tok_s > 0
        assert r.decode_tok_s == np.median(r.decode)
    assert results[1].weights_mib < results[0].weights_mib <= results[0].file_mib
    assert results[0].n_params == dense.n_params
    table = format_bench_table(results)
    assert "| dense.gguf |" in table and "| 1.000 | 1.000 | 1.000 | 1.00 |" in table
    assert all(len(r.decode_cpu) == 3 and r.decode_tok_cpu_s > 0 for r in results)


def test_cascade_feeds_the_decision_text_to_the_mpc_stage(smol_tokenizer, tmp_path):
    report = export_gguf(tiny_model("llama"), smol_tokenizer, tmp_path / "model.gguf")
    seen = []

    def build_mpc_prompt(decision_text):
        seen.append(decision_text)
        return [{"role": "system", "content": "Tune the MPC."}, {"role": "user", "content": decision_text}]

    cases = [CascadeCase("overtake", "Car ahead is slower. Decide.", build_mpc_prompt)]
    with (
        LlamaCppRunner(report.path, n_ctx=256, threads=1) as decision,
        LlamaCppRunner(report.path, n_ctx=256, threads=1) as mpc,
    ):
        results = run_cascade(decision, mpc, cases, decision_max_tokens=12, mpc_max_tokens=7)
    (result,) = results
    assert seen == [result.decision.text]
    messages = [{"role": "user", "content": "Car ahead is slower. Decide."}]
    template_ids = smol_tokenizer.apply_chat_template(messages, add_generation_prompt=True, return_dict=True)[
        "input_ids"
    ]
    assert result.decision.prompt_tokens == len(template_ids), (
        "llama.cpp renders the GGUF's chat template as HF"
    )
    assert 1 <= result.decision.generated_tokens <= 12 and 1 <= result.mpc.generated_tokens <= 7
    assert result.seconds == result.decision.seconds + result.mpc.seconds > 0
    assert "| overtake |" in format_cascade_table(results)


class _Recording:
    """A real runner that also records which pair's stage called it, in order."""

    def __init__(self, runner, calls, name):
        self.runner, self.calls, self.name = runner, calls, name

    def chat(self, prompt, max_tokens, **options):
        self.calls.append(self.name)
        return self.runner.chat(prompt, max_tokens, **options)


def test_cascades_side_by_side_take_turns_and_match_one_pair_alone(smol_tokenizer, tmp_path):
    report = export_gguf(tiny_model("llama"), smol_tokenizer, tmp_path / "model.gguf")
    cases = [
        CascadeCase(f"case {i}", f"Car {i} ahead. Decide.", lambda text: f"Tune the MPC: {text}")
        for i in range(3)
    ]
    calls = []
    with LlamaCppRunner(report.path, n_ctx=256, threads=1) as runner:
        pairs = {name: CascadePair(_Recording(runner, calls, f"{name} decision"),
                                   _Recording(runner, calls, f"{name} mpc"), cases)
                 for name in ("a", "b")}  # fmt: skip
        together = run_cascades(pairs, decision_max_tokens=6, mpc_max_tokens=5)
        alone = run_cascade(runner, runner, cases, decision_max_tokens=6, mpc_max_tokens=5)
    # Case by case, each pair in turn, the first pair rotating: a then b, b then a, a then b.
    turns = [call.split()[0] for call in calls[::2]]
    assert turns == ["a", "b", "b", "a", "a", "b"]
    assert calls[1::2] == [f"{name} mpc" for name in turns]
    for results in together.values():
        assert [r.case for r in results] == [c.name for c in cases]
        assert [(r.decision.text, r.mpc.text) for r in results] == [
            (r.decision.text, r.mpc.text) for r in alone
        ]
    assert run_cascades({}) == {}
    with pytest.raises(ValueError, match=r"as many cases each; got \{'a': 3, 'b': 2\}"):
        run_cascades({"a": CascadePair(runner, runner, cases), "b": CascadePair(runner, runner, cases[:2])})


def test_the_prompt_cache_keeps_the_shared_prefix_and_changes_no_token(smol_tokenizer, tmp_path):
    report = export_gguf(tiny_model("llama"), smol_tokenizer, tmp_path / "model.gguf")
    instructions = "You tune a racing MPC. Parameters: v_max, a_max, track_safety_margin, weight_speed. " * 4
    cases = [
        CascadeCase(f"case {i}", f"{instructions}Car {i} ahead at {i + 2} m/s. Decide.",
                    lambda text: f"{instructions}The decision module said: {text}")
        for i in range(3)
    ]  # fmt: skip
    with ExitStack() as stack:  # side by side, each pair with runners of its own
        runners = [stack.enter_context(exact_runner(report.path, n_ctx=512)) for _ in range(4)]
        answers = run_cascades(
            {"cold": CascadePair(*runners[:2], cases), "cached": CascadePair(*runners[2:], cases, reuse_prefix=True)},
            decision_max_tokens=8, mpc_max_tokens=8,
        )  # fmt: skip
    cold, cached = answers["cold"], answers["cached"]
    assert [(r.decision.text, r.mpc.text) for r in cached] == [(r.decision.text, r.mpc.text) for r in cold]
    assert all(r.decision.reused_tokens == r.mpc.reused_tokens == 0 for r in cold)
    shared = len(smol_tokenizer(instructions).input_ids) - 1  # its last token may merge with what follows
    assert cached[0].decision.reused_tokens == 0
    for r in cached[1:]:  # the instructions (after the chat template's opening) come from the previous call
        assert shared < r.decision.reused_tokens < r.decision.prompt_tokens
        assert shared < r.mpc.reused_tokens < r.mpc.prompt_tokens
    means, rows = cascade_rows(cached)
    assert [row["mpc_text"] for row in rows] == [r.mpc.text for r in cached]
    assert means["decision_reused_tokens"] == sum(r.decision.reused_tokens for r in cached) / 3
    assert means["seconds"] == pytest.approx(sum(r.seconds for r in cached) / 3) and "mpc_text" not in means
