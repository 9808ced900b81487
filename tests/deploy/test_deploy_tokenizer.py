"""The tokenizer written into the GGUF file splits text as the Hugging Face tokenizer does, in llama.cpp."""

from __future__ import annotations

import json
import shutil

import pytest
from deploy_models import tiny_model
from gguf import GGUFReader

from bpf_prune.export import _LLAMA3_SPLIT, _QWEN2_SPLIT, export_gguf
from bpf_train.deploy import LlamaCppRunner

TEXT = (
    "Hello world! It's 2024: 1234567 apples,\n\n  indented\tTabs   spaces ÄÖÜ ñ 日本語 🚀 don't I'LL "
    "<|im_start|>user\nHi<|im_end|>"
)
BYTE_LEVEL = {"type": "ByteLevel", "add_prefix_space": False, "trim_offsets": True, "use_regex": True}
PRE_TOKENIZERS = {
    "gpt-2": BYTE_LEVEL,
    "smollm": {
        "type": "Sequence",
        "pretokenizers": [{"type": "Digits", "individual_digits": True}, BYTE_LEVEL],
    },
    "qwen2": {
        "type": "Sequence",
        "pretokenizers": [
            {"type": "Split", "pattern": {"Regex": _QWEN2_SPLIT}, "behavior": "Isolated", "invert": False},
            {**BYTE_LEVEL, "use_regex": False},
        ],
    },
    "llama-bpe": {
        "type": "Sequence",
        "pretokenizers": [
            {"type": "Split", "pattern": {"Regex": _LLAMA3_SPLIT}, "behavior": "Isolated", "invert": False},
            {**BYTE_LEVEL, "use_regex": False},
        ],
    },
}


def tokenizer_with(embedded_model_dir, tmp_path, pre_tokenizer):
    """SmolLM2's tokenizer with another pre-tokenizer, and one merge swapped for ``1 2 -> 12``.

    SmolLM2 has no multi-digit tokens, so without that merge digit splitting (gpt-2 vs smollm, llama-bpe's
    groups of three vs qwen2's single digits) would not change any token and a wrong mapping would pass.
    """
    from transformers import AutoTokenizer

    folder = tmp_path / "tokenizer"
    folder.mkdir()
    for name in ("tokenizer_config.json", "chat_template.jinja"):
        shutil.copy(embedded_model_dir / name, folder / name)
    spec = json.loads((embedded_model_dir / "tokenizer.json").read_text())
    spec["pre_tokenizer"] = pre_tokenizer
    vocab, merges = spec["model"]["vocab"], spec["model"]["merges"]
    assert merges[-1] == ["ect", "able"] and vocab.pop("ectable") == len(vocab)
    vocab["12"], merges[-1] = len(vocab), ["1", "2"]
    (folder / "tokenizer.json").write_text(json.dumps(spec))
    return AutoTokenizer.from_pretrained(folder)


@pytest.mark.parametrize("pre", PRE_TOKENIZERS)
def test_llama_cpp_tokenizes_like_transformers(pre, embedded_model_dir, tmp_path):
    tokenizer = tokenizer_with(embedded_model_dir, tmp_path, PRE_TOKENIZERS[pre])
    report = export_gguf(tiny_model("llama", num_hidden_layers=1), tokenizer, tmp_path / "model.gguf")
    assert report.tokenizer_pre == pre
    with LlamaCppRunner(report.path, n_ctx=64, threads=1) as runner:
        assert runner.tokenize(TEXT) == tokenizer.encode(TEXT, add_special_tokens=False)


def test_metadata_carries_special_tokens_and_chat_template(smol_tokenizer, tmp_path):
    report = export_gguf(tiny_model("qwen2", num_hidden_layers=1), smol_tokenizer, tmp_path / "model.gguf")
    fields = GGUFReader(report.path).fields
    assert fields["tokenizer.chat_template"].contents() == smol_tokenizer.chat_template
    assert fields["tokenizer.ggml.bos_token_id"].contents() == smol_tokenizer.bos_token_id
    assert fields["tokenizer.ggml.eos_token_id"].contents() == smol_tokenizer.eos_token_id
    assert fields["tokenizer.ggml.add_bos_token"].contents() is False
    tokens = fields["tokenizer.ggml.tokens"].contents()
    assert len(tokens) == 49152 and tokens[:3] == ["<|endoftext|>", "<|im_start|>", "<|im_end|>"]
    assert len(fields["tokenizer.ggml.merges"].contents()) == 48900
