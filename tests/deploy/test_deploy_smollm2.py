"""The real SmolLM2-135M-Instruct (dense): F16 export in llama.cpp = transformers; Q5_K_M still answers."""

from __future__ import annotations

import numpy as np
import pytest
from deploy_models import exact_runner, hf_greedy, hf_logits

from bpf_train.deploy import ExportConfig, LlamaCppRunner, export_model

pytestmark = pytest.mark.slow

QUESTIONS = ["What is the capital of France?", "Name three colours of a traffic light."]


@pytest.fixture(scope="module")
def smollm2(embedded_model_dir):
    from bpf_train.models import load_model_and_tokenizer

    return load_model_and_tokenizer(str(embedded_model_dir))


def test_f16_export_matches_transformers(smollm2, tmp_path):
    model, tokenizer = smollm2
    result = export_model(
        ExportConfig(output=str(tmp_path / "smollm2-f16.gguf"), quant="F16"), model, tokenizer
    )
    assert result.export.arch == "llama" and result.export.padded == {}  # 1536 is already a multiple of 256
    with exact_runner(result.path) as runner:
        for question in QUESTIONS:
            ids = tokenizer.apply_chat_template(
                [{"role": "user", "content": question}], add_generation_prompt=True, return_dict=True
            )["input_ids"]
            expected = hf_greedy(model, ids, 32)
            assert runner.greedy(ids, 32) == expected
            got, want = runner.logits(ids + expected), hf_logits(model, ids + expected)
            assert np.abs(got - want).max() <= 1e-2 * np.abs(want).max()


def test_q5_k_m_still_answers(smollm2, tmp_path):
    model, tokenizer = smollm2
    result = export_model(
        ExportConfig(output=str(tmp_path / "smollm2-q5km.gguf"), quant="Q5_K_M"), model, tokenizer
    )
    assert result.path.stat().st_size < 0.45 * 2 * result.export.n_params  # F16: 2 bytes a weight
    with LlamaCppRunner(result.path, n_ctx=256, threads=1) as runner:
        answer = runner.chat(QUESTIONS[0], max_tokens=24)
    assert "Paris" in answer.text
