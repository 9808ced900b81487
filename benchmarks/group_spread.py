"""Would GRPO's groups disagree? A run's model, sampled on its GRPO prompts at several temperatures.

    python benchmarks/group_spread.py runs/x                       # its sft/final, T 0.7 1.0 1.5, 4 per group
    python benchmarks/group_spread.py runs/x --stage rl --temperatures 1.0 2.0 --group 8

GRPO learns only from groups whose completions score differently (the advantage is the reward minus the
group's mean), so a model that writes the same answer four times gets no gradient at all. For each of the
run's GRPO prompts (the rows its RL stage trains on) this samples ``--group`` completions at each temperature,
scores them with the env, and prints the mean within-group reward standard deviation, how many groups have
any spread, the distinct texts and answer dicts per group, the mean reward and the token entropy of the
tempered distribution.
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import gymnasium
import numpy as np
import torch

import racellm_env  # noqa: F401  (registers the envs)
from bpf_train import data
from bpf_train.config import RunConfig
from bpf_train.models import load_tokenizer
from bpf_train.run import grpo_rows
from bpf_train.stages import FINAL, load_model
from racellm_env.episodes import ENV_IDS

DICT = re.compile(r"\{.*\}", re.S)


def sample(model, tokenizer, prompt: list[dict], group: int, temperature: float, max_new_tokens: int):
    """``group`` sampled completions of one prompt, and the mean entropy (nats) of their tokens."""
    text = tokenizer.apply_chat_template(prompt, tokenize=False, add_generation_prompt=True)
    ids = tokenizer(text, return_tensors="pt", add_special_tokens=False)
    batch = {key: value.repeat(group, 1) for key, value in ids.items()}
    out = model.generate(
        **batch,
        max_new_tokens=max_new_tokens,
        do_sample=True,
        temperature=temperature,
        top_k=0,
        top_p=1.0,
        pad_token_id=tokenizer.pad_token_id,
        output_scores=True,
        return_dict_in_generate=True,
    )
    tokens = out.sequences[:, ids["input_ids"].shape[1] :]
    logp = torch.stack([torch.log_softmax(scores.float(), -1) for scores in out.scores], 1)
    entropy = -(logp.exp() * logp.nan_to_num(0.0, 0.0, 0.0)).sum(-1)
    alive = tokens != tokenizer.pad_token_id
    texts = [tokenizer.decode(row, skip_special_tokens=True) for row in tokens]
    return texts, float(entropy[alive].mean())


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("run", type=Path, help="a run folder (config.yaml and <stage>/final)")
    parser.add_argument("--stage", default="sft", help="whose model: sft, rl or recovery")
    parser.add_argument("--temperatures", type=float, nargs="+", default=[0.7, 1.0, 1.5])
    parser.add_argument("--group", type=int, default=4, help="completions per prompt")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    config = RunConfig.load(args.run / "config.yaml")
    model = load_model(args.run / args.stage / FINAL, config).eval()
    tokenizer = load_tokenizer(config.model)
    rows = grpo_rows(config)
    env = gymnasium.make(ENV_IDS[config.module], **config.env_kwargs("train"))
    torch.manual_seed(args.seed)
    print(f"{args.run}/{args.stage}: {len(rows)} GRPO prompts, {args.group} completions each")
    for temperature in args.temperatures:
        spreads, means, texts_per_group, dicts_per_group, entropies = [], [], [], [], []
        for row in rows:
            with torch.no_grad():
                texts, entropy = sample(
                    model, tokenizer, row["prompt"], args.group, temperature, config.completion_tokens
                )
            rewards = []
            for text in texts:
                env.reset(seed=row["env_seed"], options=data.env_options(row))
                rewards.append(env.step(text)[1])
            spreads.append(float(np.std(rewards)))
            means.append(float(np.mean(rewards)))
            texts_per_group.append(len(set(texts)))
            dicts_per_group.append(len({m.group(0) if (m := DICT.search(t)) else None for t in texts}))
            entropies.append(entropy)
        print(
            f"T {temperature:g}: reward sd within group {np.mean(spreads):.3f} (groups with spread "
            f"{sum(s > 0 for s in spreads)}/{len(rows)}), mean reward {np.mean(means):.3f}, distinct texts "
            f"{np.mean(texts_per_group):.1f}, distinct dicts {np.mean(dicts_per_group):.1f} of {args.group}, "
            f"token entropy {np.mean(entropies):.3f} nats",
            flush=True,
        )
    env.close()


if __name__ == "__main__":
    main()
