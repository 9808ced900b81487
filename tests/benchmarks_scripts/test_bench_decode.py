"""bench_decode's llama.cpp generator samples a group from one prefill whose KV cache every row shares."""

from __future__ import annotations

import pytest
import torch
import transformers

from bench_decode import llama_cpp_group
from bpf_prune.export import export_gguf
from bpf_train.deploy import LlamaCppRunner


@pytest.fixture(scope="module")
def tiny_gguf(embedded_model_dir, tmp_path_factory):
    """A tiny random Llama over SmolLM2's vocabulary, exported to F32."""
    torch.manual_seed(0)
    config = transformers.LlamaConfig(
        vocab_size=49152, hidden_size=64, num_attention_heads=4, num_key_value_heads=2, head_dim=16,
        intermediate_size=96, num_hidden_layers=2, max_position_embeddings=256, initializer_range=0.2,
        tie_word_embeddings=True, bos_token_id=1, eos_token_id=2,
    )  # fmt: skip
    model = transformers.AutoModelForCausalLM.from_config(config).eval()
    tokenizer = transformers.AutoTokenizer.from_pretrained(embedded_model_dir)
    path = tmp_path_factory.mktemp("generator") / "tiny-f32.gguf"
    export_gguf(model, tokenizer, path, dtype="f32", align_mlp=0)
    return path


PROMPT = [510, 2365, 3587, 15087, 15519, 690, 260, 23790, 2767, 30]


def test_every_row_continues_the_shared_prompt_as_llama_cpp_alone_does(tiny_gguf):
    """At a temperature near zero every row is llama.cpp's own greedy continuation of the prompt: the copied
    KV cache holds the prompt for each row, and each row decodes at its own positions."""
    rows = llama_cpp_group(str(tiny_gguf), PROMPT, rows=3, tokens=5, temperature=1e-6, threads=1)
    with LlamaCppRunner(tiny_gguf, n_ctx=64, threads=1, exact_kv=True) as runner:
        greedy = runner.greedy(PROMPT, 5)
    assert rows == [greedy] * 3


def test_rows_sample_apart_and_repeat_from_a_seed(tiny_gguf):
    first = llama_cpp_group(str(tiny_gguf), PROMPT, rows=4, tokens=6, temperature=1.0, threads=1, seed=3)
    again = llama_cpp_group(str(tiny_gguf), PROMPT, rows=4, tokens=6, temperature=1.0, threads=1, seed=3)
    assert first == again
    assert len({tuple(row) for row in first}) > 1
    assert all(len(row) == 6 for row in first)
