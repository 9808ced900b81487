"""Tokens of every prompt style, with the chat template, as the embedded model's tokenizer counts them.

    python benchmarks/prompt_tokens.py                  # history of 3 and 10 samples, both modules
    python benchmarks/prompt_tokens.py --samples 3 --model <folder>

Every SFT example and every GRPO completion pays for its prompt's tokens in the forward and backward
pass, so on CPUs the prompt style sets most of the cost of a training step. Figures are the median over
training prompts of 20 seeded resets on the training track (the command and state vary, the length barely).
"""

from __future__ import annotations

import argparse

import gymnasium
import numpy as np

import racellm_env  # noqa: F401  (registers the envs)
from bpf_train.models import EMBEDDED, load_tokenizer
from racellm_env.prompts import PROMPT_STYLES

RESETS = 20


def prompt_tokens(tokenizer, env_id: str, style: str, samples: int, **options) -> int:
    """Median tokens of ``env_id``'s prompts in ``style`` with ``samples`` history rows (and any other config
    ``options``), chat template included."""
    env = gymnasium.make(
        env_id, track="training_ring", history_samples=samples, prompt_style=style, **options
    )
    counts = []
    for seed in range(RESETS):
        observation, _ = env.reset(seed=seed)
        messages = [{"role": "user", "content": observation["prompt"]}]
        text = tokenizer.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)
        counts.append(len(tokenizer(text, add_special_tokens=False)["input_ids"]))
    env.close()
    return int(np.median(counts))


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--model", default=EMBEDDED, help="model spec whose tokenizer counts")
    parser.add_argument("--samples", type=int, nargs="+", default=[3, 10], help="history rows")
    args = parser.parse_args()
    tokenizer = load_tokenizer(args.model)
    print(f"| module | history rows | {' | '.join(PROMPT_STYLES)} |")
    print("|---|---:|" + "---:|" * len(PROMPT_STYLES))
    for env_id, module, options in (
        ("RaceLLM-v0", "mpc", {}),
        ("RaceLLM-v0", "mpc, decision_context", {"decision_context": True}),
        ("RaceLLMDecision-v0", "decision", {}),
    ):
        for samples in args.samples:
            counts = [prompt_tokens(tokenizer, env_id, s, samples, **options) for s in PROMPT_STYLES]
            print(f"| {module} | {samples} | {' | '.join(map(str, counts))} |")


if __name__ == "__main__":
    main()
