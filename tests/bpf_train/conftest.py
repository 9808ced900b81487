"""A tiny model with a tiny tokenizer, both built here, so that whole runs take seconds per step.

The tokenizer is a byte-level BPE trained on the envs' own prompts and answers (vocabulary 512) with the
embedded SmolLM2's chat template and special tokens; the model is a 2-layer Llama with GQA.
"""

from __future__ import annotations

import gymnasium
import pytest
import torch

import racellm_env  # noqa: F401
from racellm_env import prompts

VOCAB = 512


def _corpus() -> list[str]:
    texts = []
    for env_id in ("RaceLLM-v0", "RaceLLMDecision-v0"):
        env = (
            gymnasium.make(env_id, track="training_ring", history_samples=2, duration=1.0)
            if env_id == "RaceLLM-v0"
            else gymnasium.make(env_id, track="training_ring", history_samples=2)
        )
        for seed in range(6):
            observation, _ = env.reset(seed=seed)
            texts.append(observation["prompt"])
    texts.append(
        prompts.format_answer({"v_max": 3.5, "track_safety_margin": 0.7}, "The driver wants 3.5 m/s.")
    )
    texts.append(prompts.format_verdict(True, "The speed matches."))
    return texts


@pytest.fixture(scope="module", autouse=True)
def empty_teacher_cache(tmp_path_factory, embedded_model_dir):
    """Every test module starts with an empty teacher cache: no test may depend on a warm one (the embedded
    model is converted, or found, in the real cache first)."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("BPF_CACHE_DIR", str(tmp_path_factory.mktemp("bpf-cache")))
        yield


@pytest.fixture(scope="session")
def tiny_model_dir(tmp_path_factory, embedded_model_dir):
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import AutoTokenizer, LlamaConfig, LlamaForCausalLM, PreTrainedTokenizerFast

    reference = AutoTokenizer.from_pretrained(embedded_model_dir)
    specials = ["<|endoftext|>", "<|im_start|>", "<|im_end|>"]
    bpe = Tokenizer(models.BPE())
    bpe.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    bpe.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=VOCAB, special_tokens=specials, initial_alphabet=pre_tokenizers.ByteLevel.alphabet()
    )
    bpe.train_from_iterator(_corpus(), trainer)
    tokenizer = PreTrainedTokenizerFast(
        tokenizer_object=bpe,
        bos_token="<|im_start|>",
        eos_token="<|im_end|>",
        pad_token="<|endoftext|>",
        unk_token="<|endoftext|>",
    )
    tokenizer.chat_template = reference.chat_template
    folder = tmp_path_factory.mktemp("tiny-llama")
    torch.manual_seed(0)
    config = LlamaConfig(
        vocab_size=len(tokenizer), hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=4,
        num_key_value_heads=2, head_dim=8, max_position_embeddings=8192, tie_word_embeddings=True,
        bos_token_id=tokenizer.bos_token_id, eos_token_id=tokenizer.eos_token_id, pad_token_id=tokenizer.pad_token_id,
    )  # fmt: skip
    LlamaForCausalLM(config).save_pretrained(folder)
    tokenizer.save_pretrained(folder)
    return folder
