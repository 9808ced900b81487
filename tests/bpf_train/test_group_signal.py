"""frac_reward_zero_std: the share of a step's prompt groups whose rewards are all equal, counted on the
groups as scored (as generated), logged per GRPO step."""

from bpf_train import data
from bpf_train.rewards import ZERO_STD, EnvRewards
from racellm_env import prompts

ENV = {"split": "train", "track": "training_ring", "history_samples": 2, "duration": 1.0}


def test_the_share_of_groups_without_spread_counts_each_prompts_group_since_the_last_log():
    rows = data.rl_prompts("mpc", 3, ENV, seed=0)
    keys = ("env_seed", "command", "behavior", "target_speed")
    answer = prompts.format_answer({"v_max": 2.0}, "slower")
    groups = [[answer] * 2, [answer, "no answer"], ["no answer"] * 2]
    batch = [(row, text) for row, texts in zip(rows, groups, strict=True) for text in texts]
    rewards = EnvRewards("mpc", 1, **ENV)
    try:
        rewards.score([r["prompt"] for r, _ in batch], [t for _, t in batch], **{k: [r[k] for r, _ in batch] for k in keys})
        logged = rewards.pop_spread()
        assert logged[ZERO_STD] == 2 / 3  # the two groups of equal answers; the mixed group has a spread
        assert logged["spread/reward"] > 0
        assert rewards.pop_spread() == {}  # nothing scored since: no entry, rather than a made-up 0
    finally:
        rewards.close()
