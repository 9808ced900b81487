"""Tiny deterministic Llama/Qwen2/Mistral models with the real SmolLM2 vocabulary, pruned with bpf_prune,
and the reference computations (transformers logits and greedy tokens) the llama.cpp runs are checked against.

(A module with its own name, not conftest: test folders share one ``conftest`` module name.)
"""

from __future__ import annotations

import numpy as np
import torch

FAMILIES = ("llama", "qwen2", "mistral")
PROMPT = "The quick brown fox jumps over the lazy dog. Then it counts: 1, 2, 3."
CALIBRATION = [
    "The car enters the corner late and brakes hard before turning in.",
    "A race engineer watches tyre temperatures and fuel use on every lap.",
    "Wet tarmac lowers grip, so the controller widens the safety margin.",
] * 8


def tiny_model(family: str, *, seed: int = 0, **overrides):
    """A tiny random ``*ForCausalLM`` over SmolLM2's 49152-token vocabulary, in eval mode.

    Weights are rounded to float16, so an F16 export is lossless and any difference from transformers is
    llama.cpp's arithmetic; norms and biases are randomised so that a wrong mapping shows.
    """
    import transformers

    config_class = {
        "llama": transformers.LlamaConfig,
        "qwen2": transformers.Qwen2Config,
        "mistral": transformers.MistralConfig,
    }[family]
    options = dict(
        vocab_size=49152,
        hidden_size=64,
        num_attention_heads=4,
        num_key_value_heads=2,
        head_dim=16,
        intermediate_size=96,
        num_hidden_layers=3,
        max_position_embeddings=256,
        initializer_range=0.2,
        tie_word_embeddings=True,
        bos_token_id=1,
        eos_token_id=2,
    )
    options.update(overrides)
    torch.manual_seed(seed)
    model = transformers.AutoModelForCausalLM.from_config(config_class(**options), dtype=torch.float32)
    with torch.no_grad():
        for name, param in model.named_parameters():
            if name.endswith("bias") or "norm" in name:
                param.add_(torch.randn_like(param) * 0.3)
            param.copy_(param.half().float())
    return model.eval()


def prune(model, tokenizer, ratio: float, **options):
    """Prune ``model`` in place with bpf_prune (Taylor scores on a small calibration batch)."""
    from bpf_prune import Pruner, calibration_batch, next_token_loss

    batch = calibration_batch(tokenizer, CALIBRATION, num_samples=4, seq_len=32)
    Pruner(model, next_token_loss(batch), **options).prune_to(ratio)
    model.zero_grad(set_to_none=True)
    return model.eval()


def prune_mlp_to(model, widths):
    """Keep the first ``widths[i]`` MLP channels of layer i (bpf_prune's surgery)."""
    from bpf_prune.groups import layer_families
    from bpf_prune.surgery import slice_family, sync_config

    for index, width in enumerate(widths):
        mlp = layer_families(model, index).mlp
        if width < mlp.count:
            slice_family(mlp, torch.arange(width))
    sync_config(model)


def hf_logits(model, ids: list[int]) -> np.ndarray:
    with torch.no_grad():
        return model(torch.tensor([ids])).logits[0].float().numpy()


def hf_greedy(model, ids: list[int], n_new: int) -> list[int]:
    """Greedy continuation with a KV cache (EOS does not stop it, like the llama.cpp side)."""
    new: list[int] = []
    with torch.no_grad():
        out = model(torch.tensor([ids]), use_cache=True)
        while len(new) < n_new:
            new.append(int(out.logits[0, -1].argmax()))
            out = model(torch.tensor([new[-1:]]), cache=out.cache, use_cache=True)
    return new


def exact_runner(path, n_ctx: int = 128):
    """llama.cpp with every position's logits and an F32 KV cache, on one thread: two threads spin-wait on
    each other and slow down a hundredfold when other work shares this machine's two cores."""
    from bpf_train.deploy import LlamaCppRunner

    return LlamaCppRunner(path, n_ctx=n_ctx, threads=1, logits_all=True, exact_kv=True)


RUN_SETTINGS = dict(
    history_samples=2, prompt_style="minimal", eval_episodes=1, eval_decision_cases=4, max_completion_length=24
)  # fmt: skip


def tiny_run(folder, tokenizer, module: str):
    """A run folder whose final model is a tiny Llama over SmolLM2's vocabulary (no training: the evaluation
    only needs ``config.yaml`` and ``sft/final``)."""
    from bpf_train.config import resolve
    from bpf_train.run import prepare_folder

    config = resolve(overrides={**RUN_SETTINGS, "module": module, "recipe": "dense", "target": 0.0,
                                "run_dir": str(folder)})  # fmt: skip
    prepare_folder(config)
    final = folder / "sft" / "final"
    tiny_model("llama", seed=3, max_position_embeddings=2048).save_pretrained(final)
    tokenizer.save_pretrained(final)
    return folder
