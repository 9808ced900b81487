"""GGUF export: the file run in llama.cpp computes what transformers computes, dense and pruned."""

from __future__ import annotations

import numpy as np
import pytest
from deploy_models import (
    FAMILIES,
    PROMPT,
    exact_runner,
    hf_greedy,
    hf_logits,
    prune,
    prune_mlp_to,
    tiny_model,
)
from gguf import GGUFReader

from bpf_prune.export import export_gguf

N_NEW = 32
VARIANTS = {
    # name: (bpf_prune options, GGUF architecture expected per family)
    "dense": (None, {"llama": "llama", "qwen2": "qwen2", "mistral": "llama"}),
    # every layer pruned alike (a stock shape); llama.cpp's qwen2 needs heads * head_dim == hidden: llama
    "uniform": (dict(ratio=0.3, layers="all", attention="kv_groups"), dict.fromkeys(FAMILIES, "llama")),
    "per_layer": (
        dict(ratio=0.4, allocation="global", layers="all", attention="kv_groups"),
        dict.fromkeys(FAMILIES, "deci"),
    ),
    # query heads removed evenly from every KV group: llama.cpp's n_head / n_head_kv holds in every layer
    "query_uniform": (
        dict(ratio=0.3, layers="all", attention="query_heads"),
        dict.fromkeys(FAMILIES, "llama"),
    ),
    "query_per_layer": (
        dict(ratio=0.4, allocation="global", layers="all", attention="query_heads"),
        dict.fromkeys(FAMILIES, "deci"),
    ),
}


def _check_against_transformers(model, tokenizer, path, rtol=1e-2):
    ids = tokenizer.encode(PROMPT)
    expected_tokens = hf_greedy(model, ids, N_NEW)
    with exact_runner(path) as runner:
        assert runner.greedy(ids, N_NEW) == expected_tokens
        sequence = ids + expected_tokens
        got, want = runner.logits(sequence), hf_logits(model, sequence)
    scale = np.abs(want).max()
    assert np.abs(got - want).max() <= rtol * scale, (
        f"max |diff| {np.abs(got - want).max():.2e}, scale {scale:.1f}"
    )
    assert (got.argmax(-1) == want.argmax(-1)).all()


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("family", FAMILIES)
def test_f16_export_matches_transformers(family, variant, smol_tokenizer, tmp_path):
    model = tiny_model(family)
    how, arch = VARIANTS[variant]
    if how is not None:
        prune(model, smol_tokenizer, **how)
    report = export_gguf(model, smol_tokenizer, tmp_path / "model.gguf", dtype="f16", align_mlp=32)
    assert report.arch == arch[family]
    widths = [layer.mlp.gate_proj.weight.shape[0] for layer in model.model.layers]
    assert [layer.n_ff for layer in report.layers] == [-(-w // 32) * 32 for w in widths]
    heads = [layer.self_attn.q_proj.weight.shape[0] // 16 for layer in model.model.layers]
    kv_heads = [layer.self_attn.k_proj.weight.shape[0] // 16 for layer in model.model.layers]
    if variant.startswith("query"):
        assert kv_heads == [2, 2, 2] and heads != [4, 4, 4], "query heads go, KV heads stay"
    if variant.endswith("per_layer"):
        assert len(set(heads)) > 1, "the global allocation should leave layers with different head counts"
        fields = GGUFReader(report.path).fields
        assert fields["deci.attention.head_count"].contents() == heads
        assert fields["deci.feed_forward_length"].contents() == [layer.n_ff for layer in report.layers]
    _check_against_transformers(model, smol_tokenizer, report.path)


def test_untied_output_and_f32(smol_tokenizer, tmp_path):
    model = tiny_model("llama", tie_word_embeddings=False, seed=1)
    report = export_gguf(model, smol_tokenizer, tmp_path / "model.gguf", dtype="f32", align_mlp=0)
    types = {t.name: t.tensor_type.name for t in GGUFReader(report.path).tensors}
    assert types["output.weight"] == types["blk.0.attn_q.weight"] == "F32"
    _check_against_transformers(model, smol_tokenizer, report.path, rtol=1e-5)


def test_tied_embedding_writes_no_output_tensor(smol_tokenizer, tmp_path):
    report = export_gguf(tiny_model("qwen2"), smol_tokenizer, tmp_path / "model.gguf")
    names = {t.name for t in GGUFReader(report.path).tensors}
    assert "output.weight" not in names and "token_embd.weight" in names
    assert {"blk.0.attn_q.bias", "blk.0.attn_k.bias", "blk.0.attn_v.bias"} <= names


def test_alignment_pass_is_exact_and_skips_aligned_layers(smol_tokenizer, tmp_path):
    """Zero-padding the MLP changes no logit: bitwise when the widths are multiples of llama.cpp's SIMD step
    (32; then the padded zeros only add zeros to its accumulators), otherwise up to summation order."""
    ids = smol_tokenizer.encode(PROMPT)
    for widths, exact in (((64, 256, 32), True), ((40, 256, 77), False)):
        model = tiny_model("llama", intermediate_size=256, num_attention_heads=4)
        prune_mlp_to(model, widths)
        plain = export_gguf(model, smol_tokenizer, tmp_path / "plain.gguf", dtype="f32", align_mlp=0)
        aligned = export_gguf(model, smol_tokenizer, tmp_path / "aligned.gguf", dtype="f32", align_mlp=256)
        assert plain.padded == {}
        assert aligned.padded == {0: (widths[0], 256), 2: (widths[2], 256)}  # layer 1 was aligned: untouched
        assert [layer.n_ff for layer in aligned.layers] == [256, 256, 256]
        assert plain.arch == "deci" and aligned.arch == "llama"
        logits = []
        for report in (plain, aligned):
            with exact_runner(report.path) as runner:
                logits.append(runner.logits(ids))
        if exact:
            assert np.array_equal(logits[0], logits[1])
        else:
            assert np.abs(logits[0] - logits[1]).max() < 1e-4
            assert (logits[0].argmax(-1) == logits[1].argmax(-1)).all()


def test_kquant_fallback_report_matches_llama_cpp(smol_tokenizer, tmp_path):
    """With hidden 256 only the MLP width (200: not a multiple of 256, nor of 32) keeps ffn_down from k-quants:
    llama.cpp stores it as F16, the fallback the paper's alignment pass avoids. Padding to 256 fixes it."""
    from bpf_train.deploy import quantize

    model = tiny_model("llama", hidden_size=256, head_dim=64, intermediate_size=200, num_hidden_layers=2)
    down = {"blk.0.ffn_down.weight", "blk.1.ffn_down.weight"}
    for align, fallbacks in ((0, dict.fromkeys(down, "F16")), (256, {})):
        report = export_gguf(model, smol_tokenizer, tmp_path / f"f16-{align}.gguf", align_mlp=align)
        assert report.fallback_types("Q5_K") == fallbacks
        quantized = quantize(report.path, tmp_path / f"q-{align}.gguf", "Q5_K_M")
        assert quantized.fallbacks == fallbacks
    assert "every matrix takes k-quants" in report.summary()
    assert set(quantized.type_counts()) <= {"F32", "Q5_K", "Q6_K"}


def test_the_default_alignment_pads_a_pruned_mlp_to_its_quant_types_block_width(smol_tokenizer, tmp_path):
    """Q8_0 needs widths of 32 (not the k-quants' 256): the default pads 200 to 224, and no matrix falls back."""
    from bpf_train.deploy import export_model
    from bpf_train.deploy.config import ExportConfig

    quants = ("Q5_K_M", "Q6_K", "IQ4_XS", "Q8_0", "q4_0", "F16", "F32")
    assert [ExportConfig(quant=q).mlp_alignment for q in quants] == [256, 256, 256, 32, 32, 0, 0]
    assert ExportConfig(quant="Q5_K_M", align_mlp=0).mlp_alignment == 0
    model = tiny_model("llama", hidden_size=256, head_dim=64, intermediate_size=200, num_hidden_layers=2)
    result = export_model(ExportConfig(output=str(tmp_path / "q8.gguf")), model, smol_tokenizer)
    assert result.export.padded == {0: (200, 224), 1: (200, 224)}
    assert result.quantized.fallbacks == {} and set(result.quantized.type_counts()) <= {"F32", "Q8_0"}
