"""bench_train.py's table: each run's RL step split and token rates, side by side, from the saved record."""

from __future__ import annotations

import bench_train


def test_page_table_lists_each_runs_split_and_rates():
    row = {"run": "cpu-rl", "shape": "2 x 8, <= 192 tokens", "tokens per completion": 131.2, "step": 53.6,
           "generation": 27.2, "rewards": 1.4, "forward/backward/optimizer": 26.6, "generated tokens/s": 37.61,
           "trained tokens/s": 116.4}  # fmt: skip
    table = bench_train.page_table({"rows": [row], "command": "python benchmarks/bench_train.py --run-dir x"})
    assert "| cpu-rl | 2 x 8, <= 192 tokens | 131 | 53.6 | 27.2 | 1.4 | 26.6 | 37.6 | 116 |" in table
    assert table.endswith("Command: `python benchmarks/bench_train.py --run-dir x` (medians over the GRPO steps).")
