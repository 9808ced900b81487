"""EnvRewards: the recent scored batches that RL-stage pruning events score importance on (the best
completion of each prompt group). The pool's own tests are in tests/racellm_env/test_pool.py."""

from __future__ import annotations

import torch
from transformers import AutoModelForCausalLM, AutoTokenizer

from bpf_prune import rollout_nll
from bpf_train import data
from bpf_train.rewards import EnvRewards

ENV = {"split": "train", "track": "training_ring", "history_samples": 2, "duration": 1.0}


def score(rewards: EnvRewards, row: dict, completions: list[str]) -> None:
    keys = ("env_seed", "command", "behavior", "target_speed")
    rewards.score(
        [row["prompt"]] * len(completions), completions, **{k: [row[k]] * len(completions) for k in keys}
    )


def test_rl_events_score_the_recent_batches_and_a_resume_keeps_them(tmp_path, tiny_model_dir):
    rows = data.rl_prompts("mpc", 3, ENV, seed=0)
    batches = [["{'v_max': 2.0}", "no answer"], ["{'a_max': 5.0}"], ["{'v_min': 1.0}", "{'qv': 3.0}"]]
    rewards = EnvRewards("mpc", 1, 2, **ENV)
    try:
        for row, completions in zip(rows, batches, strict=True):
            score(rewards, row, completions)
        assert [batch["completions"] for batch in rewards.recent] == batches[1:]  # the oldest dropped
        rewards.save_recent(tmp_path)
    finally:
        rewards.close()
    resumed = EnvRewards("mpc", 1, 2, **ENV)
    resumed.load_recent(tmp_path)
    resumed.close()
    assert list(resumed.recent) == list(rewards.recent)

    tokenizer = AutoTokenizer.from_pretrained(tiny_model_dir)
    model = AutoModelForCausalLM.from_pretrained(tiny_model_dir).eval()
    recent = []  # the best completion of each of the two recent groups (the first of equals)
    for row, batch in zip(rows[1:], rewards.recent, strict=True):
        rewards_ = [result["reward"] for result in batch["results"]]
        best = rewards_.index(max(rewards_))
        recent.append((row, batch["completions"][best], batch["results"][best]))
    chat = [tokenizer.apply_chat_template(row["prompt"], tokenize=False, add_generation_prompt=True)
            for row, _, _ in recent]  # fmt: skip
    expected = rollout_nll(
        {
            "prompt_ids": [tokenizer(text, add_special_tokens=False)["input_ids"] for text in chat],
            "completion_ids": [
                tokenizer(text, add_special_tokens=False)["input_ids"] for _, text, _ in recent
            ],
            "weights": [result["reward"] for _, _, result in recent],
        }
    )
    with torch.no_grad():
        torch.testing.assert_close(resumed.rollout_loss(tokenizer)(model), expected(model), rtol=0, atol=0)
