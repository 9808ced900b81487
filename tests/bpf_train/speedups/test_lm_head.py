"""TRL's fused LM head scoring only the labelled positions on a CPU gives what scoring every position gives."""

import pytest
import torch
from transformers import AutoModelForCausalLM

from bpf_train.speedups.lm_head import labelled_positions_only

trl_utils = pytest.importorskip("trl.trainer.utils")
if not hasattr(trl_utils, "add_fused_lm_head"):
    pytest.skip("this TRL has no fused LM head", allow_module_level=True)


@pytest.fixture(scope="module")
def fused_model(tiny_model_dir):
    model = AutoModelForCausalLM.from_pretrained(tiny_model_dir, dtype=torch.float32)
    trl_utils.add_fused_lm_head(model, temperature=0.7, outputs=("log_probs", "entropy"))
    return model


def _batch():
    """Three rows as TRL trains on them: left-padded prompts of 9 tokens, answers of 3 to 5, right-padded."""
    generator = torch.Generator().manual_seed(0)
    ids = torch.randint(3, 500, (3, 14), generator=generator)
    mask = torch.ones_like(ids)
    mask[0, :2] = 0  # a shorter prompt
    mask[1, 12:] = 0  # shorter answers
    mask[2, 13:] = 0
    labels = ids.masked_fill(mask == 0, -100)
    labels[:, :9] = -100  # only the answers are scored
    return ids, mask, labels


def _scored(model, projected: list[int]):
    """Log-probabilities, entropies and the gradients of a GRPO-like loss; records the rows projected."""
    apply = trl_utils._ChunkedLogProbFunction.apply

    def recording(hidden, *args):
        projected.append(hidden.shape[0])
        return apply(hidden, *args)

    ids, mask, labels = _batch()
    model.zero_grad()
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(trl_utils._ChunkedLogProbFunction, "apply", recording)
        out = model(input_ids=ids, attention_mask=mask, labels=labels, fused_lm_head=True)
    weights = torch.linspace(-1.0, 1.0, out.log_probs.numel()).view_as(out.log_probs)
    ((out.log_probs * weights).sum() + 0.1 * out.entropy.sum()).backward()
    grads = {name: p.grad.clone() for name, p in model.named_parameters()}
    return out.log_probs.detach(), out.entropy.detach(), grads


def test_only_the_labelled_positions_are_projected_and_the_result_is_the_same(fused_model):
    every, labelled = [], []
    log_probs, entropy, grads = _scored(fused_model, every)
    with labelled_positions_only():
        compact_log_probs, compact_entropy, compact_grads = _scored(fused_model, labelled)
    ids, _, labels = _batch()
    assert every == [ids.shape[0] * (ids.shape[1] - 1)]
    assert labelled == [int((labels[:, 1:] != -100).sum())] == [12]
    torch.testing.assert_close(compact_log_probs, log_probs, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(compact_entropy, entropy, rtol=1e-5, atol=1e-6)
    for name, grad in grads.items():
        torch.testing.assert_close(compact_grads[name], grad, rtol=1e-4, atol=1e-6, msg=name)


def test_the_choice_is_restored_even_when_training_raises():
    decides = trl_utils._use_triton
    with pytest.raises(RuntimeError, match="stop"), labelled_positions_only():
        assert trl_utils._use_triton(torch.device("cpu"))
        raise RuntimeError("stop")
    assert trl_utils._use_triton is decides
