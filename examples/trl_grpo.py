"""GRPO on RaceLLM-v0 with stock TRL: the env's prompts and reward terms, a plain ``trl.GRPOTrainer``.

    python examples/trl_grpo.py                                  # the embedded SmolLM2-135M, 8 steps
    python examples/trl_grpo.py --model Qwen/Qwen2.5-0.5B-Instruct --steps 100

Nothing of bpf_train's trainer is used: ``racellm_env.trl.dataset`` gives the prompts (with the columns
that rebuild each episode) and ``racellm_env.trl.reward_functions`` one TRL reward function per term of
the env (driving, format, extraction, validity), each completion driven in the closed-loop simulator. The
embedded model (SmolLM2-135M-Instruct, shipped in a registry package) is read with bpf_train's loader, the
only helper taken from it. See docs/ecosystem.md.
"""

from __future__ import annotations

import argparse

import torch
from transformers import AutoModelForCausalLM, AutoTokenizer
from trl import GRPOConfig, GRPOTrainer

from racellm_env import trl as racellm

ENV = {"track": "training_ring", "prompt_style": "minimal", "history_samples": 4, "duration": 4.0}
"""The env of the prompts and the rewards: a short track, short prompts, 4-second turns."""


def train(model: str | None, steps: int, completion_tokens: int, output_dir: str) -> list[dict]:
    """Train for ``steps`` GRPO steps (2 prompts x 4 completions each); returns TRL's log history."""
    if model is None:
        from bpf_train.models import embedded_model_dir  # the embedded model's folder (converted once)

        model = str(embedded_model_dir())
    tokenizer = AutoTokenizer.from_pretrained(model)
    if tokenizer.pad_token is None:
        tokenizer.pad_token = tokenizer.eos_token
    config = GRPOConfig(
        output_dir=output_dir,
        max_steps=steps,
        per_device_train_batch_size=8,
        num_generations=4,
        max_completion_length=completion_tokens,
        learning_rate=2e-6,
        logging_steps=1,
        save_strategy="no",
        report_to="none",
        use_cpu=not torch.cuda.is_available(),
        bf16=torch.cuda.is_available(),
        gradient_checkpointing=False,
    )
    trainer = GRPOTrainer(
        model=AutoModelForCausalLM.from_pretrained(model, dtype=torch.float32),
        processing_class=tokenizer,
        args=config,
        train_dataset=racellm.dataset("train", count=2 * steps, **ENV),
        reward_funcs=racellm.reward_functions(**ENV),
    )
    trainer.train()
    return trainer.state.log_history


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", help="A local model folder or hub id (default: the embedded SmolLM2).")
    parser.add_argument("--steps", type=int, default=8, help="GRPO steps.")
    parser.add_argument("--completion-tokens", type=int, default=96, help="Longest completion, in tokens.")
    parser.add_argument("--output-dir", default="runs/trl-grpo", help="TRL's output folder.")
    args = parser.parse_args(argv)
    return train(args.model, args.steps, args.completion_tokens, args.output_dir)


if __name__ == "__main__":
    main()
