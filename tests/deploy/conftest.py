"""Fixtures of the deployment tests."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def smol_tokenizer(embedded_model_dir):
    from transformers import AutoTokenizer

    return AutoTokenizer.from_pretrained(embedded_model_dir)
