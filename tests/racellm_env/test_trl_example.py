"""examples/trl_grpo.py: stock TRL trains the embedded model on RaceLLM-v0's prompts and reward terms."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import pytest

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "trl_grpo.py"


@pytest.mark.slow  # the real embedded model generates and trains on CPU
def test_the_example_trains_two_grpo_steps_and_logs_every_reward_term(tmp_path, embedded_model_dir):
    spec = importlib.util.spec_from_file_location("trl_grpo", EXAMPLE)
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    history = example.main(["--steps", "2", "--completion-tokens", "24", "--output-dir", str(tmp_path)])
    steps = [entry for entry in history if "loss" in entry]
    assert [entry["step"] for entry in steps] == [1, 2]
    for entry in steps:
        for term in ("driving", "format", "extraction", "validity"):
            assert math.isfinite(entry[f"rewards/{term}/mean"])
        assert -4.0 <= entry["rewards/driving/mean"] <= 4.0
