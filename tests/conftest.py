"""Shared fixtures. Every model here is built locally or ships inside a registry package: no hub."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def embedded_model_dir():
    """A plain HF folder of the real SmolLM2-135M-Instruct (converted once from the packaged GGUF)."""
    from bpf_train.models import embedded_model_dir

    return embedded_model_dir()
