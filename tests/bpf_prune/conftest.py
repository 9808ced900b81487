"""Fixtures of the bpf_prune tests: a random token batch and its next-token loss closure."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture
def tokens():
    return torch.randint(0, 128, (2, 12), generator=torch.Generator().manual_seed(1))


@pytest.fixture
def batch_loss(tokens):
    from bpf_prune import next_token_loss

    return next_token_loss({"input_ids": tokens})
