"""rollout_nll: the reward-weighted NLL of completion tokens, from token ids, equal to a plain per-rollout loss."""

from __future__ import annotations

import pytest
import torch
from prune_helpers import tiny_model
from torch.nn import functional as F

from bpf_prune import rollout_nll

PROMPTS = [[5, 9, 3], [7, 1, 4, 4, 2, 8], [11]]
COMPLETIONS = [[6, 2], [9], [3, 3, 7, 1]]


def plain_nll(model, prompt, completion):
    """Mean NLL of the completion tokens, from an unpadded forward of one rollout."""
    ids = torch.tensor([prompt + completion])
    logits = model(input_ids=ids).logits[0, len(prompt) - 1 : -1]
    return F.cross_entropy(logits, torch.tensor(completion))


@pytest.mark.parametrize("family", ["llama", "qwen2"])
def test_rollout_nll_is_the_reward_weighted_completion_likelihood(family):
    model = tiny_model(family)
    rewards = [0.5, -1.0, 2.0]
    losses = rollout_nll({"prompt_ids": PROMPTS, "completion_ids": COMPLETIONS, "weights": rewards})(model)
    weights = torch.tensor(rewards) + 1.0 + 1e-3  # shifted to be positive (min -1), then normalised
    weights = weights / weights.sum()
    expected = sum(w * plain_nll(model, p, c) for w, p, c in zip(weights, PROMPTS, COMPLETIONS, strict=True))
    assert losses.shape == (3,)
    torch.testing.assert_close(losses.mean(), expected, atol=1e-5, rtol=1e-5)


def test_rollout_nll_reads_the_latest_rollouts_and_names_what_is_missing():
    model = tiny_model("llama")
    rollouts = {}
    loss_fn = rollout_nll(rollouts)
    with pytest.raises(ValueError, match=r"rollouts lack \['prompt_ids', 'completion_ids', 'weights'\]"):
        loss_fn(model)
    rollouts.update(prompt_ids=PROMPTS[:1], completion_ids=[torch.tensor(COMPLETIONS[0])], weights=[1.0])
    torch.testing.assert_close(loss_fn(model), plain_nll(model, PROMPTS[0], COMPLETIONS[0]).reshape(1))
    rollouts["weights"] = [1.0, 2.0]
    with pytest.raises(ValueError, match="1 prompt_ids, 1 completion_ids and 2 weights"):
        loss_fn(model)
    rollouts["weights"] = [float("nan")]
    with pytest.raises(ValueError, match="weights must be finite"):
        loss_fn(model)
    equal = rollout_nll(lambda: {"prompt_ids": PROMPTS, "completion_ids": COMPLETIONS, "weights": [3.0] * 3})
    plain = sum(plain_nll(model, p, c) for p, c in zip(PROMPTS, COMPLETIONS, strict=True)) / 3
    torch.testing.assert_close(equal(model).mean(), plain, atol=1e-5, rtol=1e-5)
