"""Unsupported models and tokenizers, corrupted weights and files, bad settings: clear errors."""

from __future__ import annotations

import json

import pytest
import torch
from deploy_models import tiny_model

from bpf_prune.export import export_gguf
from bpf_train.deploy import LlamaCppRunner, as_messages, bench_models, quantize


@pytest.fixture(scope="module")
def gguf_file(smol_tokenizer, tmp_path_factory):
    path = tmp_path_factory.mktemp("gguf") / "model.gguf"
    export_gguf(tiny_model("llama", num_hidden_layers=1), smol_tokenizer, path)
    return path


def test_unsupported_architecture_names_the_supported_ones(smol_tokenizer, tmp_path):
    import transformers

    config = transformers.Qwen3Config(
        vocab_size=49152,
        hidden_size=32,
        num_attention_heads=2,
        num_key_value_heads=1,
        head_dim=16,
        intermediate_size=64,
        num_hidden_layers=1,
    )
    model = transformers.AutoModelForCausalLM.from_config(config)
    with pytest.raises(
        ValueError, match=r"model_type 'qwen3' is not supported.*\['llama', 'mistral', 'qwen2'\]"
    ):
        export_gguf(model, smol_tokenizer, tmp_path / "model.gguf")


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (dict(hidden_act="gelu"), "hidden_act 'gelu' is not supported"),
        (
            dict(rope_parameters={"rope_type": "linear", "factor": 2.0, "rope_theta": 1e4}),
            "rope_type 'linear'",
        ),
    ],
)
def test_unsupported_config_features(overrides, message, smol_tokenizer, tmp_path):
    model = tiny_model("llama", num_hidden_layers=1, **overrides)
    with pytest.raises(ValueError, match=message):
        export_gguf(model, smol_tokenizer, tmp_path / "model.gguf")


def test_mistral_sliding_window_shorter_than_context_is_refused(smol_tokenizer, tmp_path):
    model = tiny_model("mistral", num_hidden_layers=1, sliding_window=64)
    with pytest.raises(ValueError, match="sliding_window=64 is not supported"):
        export_gguf(model, smol_tokenizer, tmp_path / "model.gguf")


def test_corrupted_weights_name_the_tensor(smol_tokenizer, tmp_path):
    model = tiny_model("llama", num_hidden_layers=2)
    with torch.no_grad():
        model.model.layers[1].mlp.down_proj.weight = torch.nn.Parameter(torch.zeros(64, 95))
    with pytest.raises(
        ValueError, match=r"blk\.1\.ffn_down\.weight has shape \(64, 95\), expected \(64, 96\)"
    ):
        export_gguf(model, smol_tokenizer, tmp_path / "model.gguf")
    model = tiny_model("llama", num_hidden_layers=2)
    model.model.layers[0].self_attn.k_proj = torch.nn.Linear(64, 24, bias=False)
    model.model.layers[0].self_attn.v_proj = torch.nn.Linear(64, 24, bias=False)
    with pytest.raises(
        ValueError, match="layer 0: q rows 64 and k rows 24 must be positive multiples of head_dim=16"
    ):
        export_gguf(model, smol_tokenizer, tmp_path / "model.gguf")
    model = tiny_model("llama", num_hidden_layers=2)
    model.model.layers[1].mlp.down_proj = torch.nn.Identity()
    with pytest.raises(ValueError, match=r"missing tensors .*blk\.1\.ffn_down\.weight"):
        export_gguf(model, smol_tokenizer, tmp_path / "model.gguf")


def test_unexpected_tensor_is_named(smol_tokenizer, tmp_path):
    model = tiny_model("llama", num_hidden_layers=1, mlp_bias=True)
    with pytest.raises(
        ValueError, match=r"tensor 'model\.layers\.0\.mlp\.gate_proj\.bias' has no GGUF counterpart"
    ):
        export_gguf(model, smol_tokenizer, tmp_path / "model.gguf")


def test_unsupported_tokenizers(embedded_model_dir, tmp_path):
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import AutoTokenizer, PreTrainedTokenizerFast

    word_level = Tokenizer(models.WordLevel({"[UNK]": 0, "a": 1}, unk_token="[UNK]"))
    word_level.pre_tokenizer = pre_tokenizers.Whitespace()
    model = tiny_model("llama", num_hidden_layers=1)
    with pytest.raises(ValueError, match=r"only byte-level BPE tokenizers .* got model 'WordLevel'"):
        export_gguf(model, PreTrainedTokenizerFast(tokenizer_object=word_level), tmp_path / "a.gguf")
    spec = json.loads((embedded_model_dir / "tokenizer.json").read_text())
    spec["pre_tokenizer"] = {
        "type": "Sequence",
        "pretokenizers": [{"type": "Whitespace"}, spec["pre_tokenizer"]],
    }
    folder = tmp_path / "tok"
    folder.mkdir()
    (folder / "tokenizer.json").write_text(json.dumps(spec))
    (folder / "tokenizer_config.json").write_text((embedded_model_dir / "tokenizer_config.json").read_text())
    with pytest.raises(ValueError, match=r"has no llama\.cpp counterpart; supported: gpt-2"):
        export_gguf(model, AutoTokenizer.from_pretrained(folder), tmp_path / "b.gguf")


def test_bad_export_settings(smol_tokenizer, tmp_path):
    model = tiny_model("llama", num_hidden_layers=1)
    with pytest.raises(ValueError, match=r"dtype='q4' is not supported; expected one of \['f16', 'f32'\]"):
        export_gguf(model, smol_tokenizer, tmp_path / "model.gguf", dtype="q4")
    with pytest.raises(ValueError, match="align_mlp=-1 must be >= 0"):
        export_gguf(model, smol_tokenizer, tmp_path / "model.gguf", align_mlp=-1)


def test_corrupted_and_missing_files(gguf_file, tmp_path):
    truncated = tmp_path / "truncated.gguf"
    truncated.write_bytes(gguf_file.read_bytes()[:100_000])
    with pytest.raises(
        ValueError, match=r"llama\.cpp could not load .*truncated\.gguf: not a complete GGUF model"
    ):
        LlamaCppRunner(truncated)
    with pytest.raises(RuntimeError, match=r"could not quantize .*truncated\.gguf to Q5_K_M"):
        quantize(truncated, tmp_path / "q.gguf")
    with pytest.raises(FileNotFoundError, match=r"nothere\.gguf does not exist"):
        quantize(tmp_path / "nothere.gguf", tmp_path / "q.gguf")
    with pytest.raises(FileNotFoundError, match=r"nothere\.gguf does not exist"):
        LlamaCppRunner(tmp_path / "nothere.gguf")


def test_bad_runtime_settings(gguf_file, tmp_path):
    with pytest.raises(ValueError, match="unknown quant type 'Q5_K_X'; common ones: Q4_0"):
        quantize(gguf_file, tmp_path / "q.gguf", "Q5_K_X")
    with pytest.raises(ValueError, match="n_gen=0 must be >= 1"):
        bench_models([gguf_file], n_prompt=8, n_gen=0, repetitions=1, threads=1)
    with pytest.raises(ValueError, match="a prompt must be a string or a non-empty list"):
        as_messages([{"role": "user"}])
    with (
        LlamaCppRunner(gguf_file, n_ctx=32, threads=1) as runner,
        pytest.raises(RuntimeError, match="logits_all"),
    ):
        runner.logits([1, 2])
