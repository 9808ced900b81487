"""Importance matrix: llama-imatrix's statistics computed in transformers, its GGUF file, and llama.cpp's
quantizer weighing its rounding by it."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from deploy_models import CALIBRATION, hf_logits, tiny_model, tiny_run
from gguf import GGUFReader
from gguf.quants import dequantize

from bpf_prune.export import export_gguf
from bpf_train.cli import main
from bpf_train.deploy import ExportConfig, LlamaCppRunner, export_model
from bpf_train.deploy.imatrix import collect, read_imatrix, write_imatrix

MATRICES = ("attn_q", "attn_k", "attn_v", "attn_output", "ffn_gate", "ffn_up", "ffn_down")


def test_statistics_are_each_input_columns_sum_of_squares(smol_tokenizer, tmp_path):
    model = tiny_model("llama")
    texts = CALIBRATION[:3]
    stats = collect(model, smol_tokenizer, texts)
    assert set(stats) == {f"blk.{i}.{m}.weight" for i in range(3) for m in MATRICES}
    ids = [smol_tokenizer(t, add_special_tokens=False, return_tensors="pt").input_ids for t in texts]
    layer = model.model.layers[0]
    with torch.no_grad():
        hidden = torch.cat([layer.input_layernorm(model.model.embed_tokens(i))[0] for i in ids]).double()
    sums, count = stats["blk.0.attn_q.weight"]
    assert count == sum(i.shape[1] for i in ids)
    np.testing.assert_allclose(sums, (hidden**2).sum(0).numpy(), rtol=1e-6)
    np.testing.assert_array_equal(stats["blk.0.attn_k.weight"][0], sums)  # the same input
    path = write_imatrix(tmp_path / "m.imatrix.gguf", stats, "three sentences")
    fields = GGUFReader(path).fields
    assert fields["general.type"].contents() == "imatrix"
    assert fields["imatrix.datasets"].contents() == ["three sentences"]
    importance = read_imatrix(path)
    np.testing.assert_allclose(importance["blk.0.attn_q.weight"], sums / count, rtol=1e-6)
    assert importance["blk.2.ffn_down.weight"].shape == (96,)


def _weighted_error(source, quantized, importance) -> float:
    """Sum over the layer matrices of the importance-weighted squared rounding error."""
    original = {t.name: t for t in GGUFReader(source).tensors}
    total = 0.0
    for tensor in GGUFReader(quantized).tensors:
        if tensor.name in importance:
            rounded = dequantize(tensor.data, tensor.tensor_type)
            exact = dequantize(original[tensor.name].data, original[tensor.name].tensor_type)
            total += float((importance[tensor.name] * (rounded - exact) ** 2).sum())
    return total


def test_the_quantizer_weighs_its_rounding_by_the_importance_matrix(smol_tokenizer, tmp_path):
    # hidden 256: k-quants apply; MLP 200 wide: the alignment pass pads ffn_down's rows, and the matrix with them
    model = tiny_model("llama", hidden_size=256, head_dim=64, intermediate_size=200, num_hidden_layers=2)
    stats = collect(model, smol_tokenizer, CALIBRATION[:6])
    path = write_imatrix(tmp_path / "m.imatrix.gguf", stats, "calibration")
    source = export_gguf(model, smol_tokenizer, tmp_path / "f16.gguf", dtype="f16", align_mlp=256).path
    files = {}
    for name, imatrix in (("plain", ""), ("weighted", str(path))):
        config = ExportConfig(output=str(tmp_path / f"{name}.gguf"), quant="Q5_K_M", imatrix=imatrix, threads=1)
        files[name] = export_model(config, model, smol_tokenizer)
    plain, weighted = files["plain"].quantized, files["weighted"].quantized
    assert plain.imatrix_entries == 0 and weighted.imatrix_entries == 2 * len(MATRICES)
    assert set(weighted.imatrix_missing) <= {"token_embd.weight"}  # llama-imatrix has no entry for it either
    assert "importance matrix of 14 entries" in files["weighted"].summary()
    importance = {
        name: np.pad(values, (0, 256 - len(values))) for name, values in read_imatrix(path).items()
    }
    assert _weighted_error(source, weighted.path, importance) < 0.95 * _weighted_error(source, plain.path, importance)
    # It still answers as trained: its logits on the calibration text are as close to transformers' as the plain
    # quantization's (a random model's top tokens are close calls, so it is not judged on them)
    ids = smol_tokenizer.encode(" ".join(CALIBRATION[:2]))
    expected = hf_logits(model, ids)
    error = {}
    for name, result in files.items():
        with LlamaCppRunner(result.path, n_ctx=64, threads=1, logits_all=True) as runner:
            error[name] = float(((runner.logits(ids) - expected) ** 2).mean())
    assert error["weighted"] <= 1.05 * error["plain"]


def test_an_importance_matrix_of_another_model_or_no_quantizer_is_refused(smol_tokenizer, tmp_path):
    model = tiny_model("llama")
    path = write_imatrix(tmp_path / "m.imatrix.gguf", collect(model, smol_tokenizer, CALIBRATION[:1]), "one")
    bigger = tiny_model("llama", hidden_size=128)
    with pytest.raises(ValueError, match=r"64 columns for blk\.0\.attn_k\.weight, the GGUF file 128: it is another"):
        export_model(ExportConfig(output=str(tmp_path / "q.gguf"), imatrix=str(path)), bigger, smol_tokenizer)
    with pytest.raises(ValueError, match="a F16 export rounds nothing"):
        export_model(ExportConfig(output=str(tmp_path / "f.gguf"), quant="F16", imatrix=str(path)), model, smol_tokenizer)
    with pytest.raises(ValueError, match="not a GGUF imatrix file"):
        read_imatrix(export_gguf(model, smol_tokenizer, tmp_path / "model.gguf").path)


def test_export_of_a_run_computes_the_matrix_on_the_task(smol_tokenizer, tmp_path, capsys):
    run = tiny_run(tmp_path / "run", smol_tokenizer, "mpc")
    output = tmp_path / "q.gguf"
    assert main(["export", str(run), "--quant", "Q4_K_M", "--imatrix", "task", "--output", str(output)]) == 0
    matrix = read_imatrix(tmp_path / "q.gguf.imatrix.gguf")
    assert len(matrix) == 3 * len(MATRICES)
    assert "importance matrix of 21 entries" in capsys.readouterr().out
    dataset = GGUFReader(tmp_path / "q.gguf.imatrix.gguf").fields["imatrix.datasets"].contents()
    assert dataset == ["run: 32 training prompts of the mpc env and the model's answers"]
    assert main(["export", str(run / "sft" / "final"), "--imatrix", "task", "--output", str(output)]) == 2
    assert "needs a run folder" in capsys.readouterr().err
