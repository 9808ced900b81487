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


def test_steps_that_reuse_a_generation_count_their_training_but_not_their_generation():
    def step(number, generated, seconds):
        entry = {"step": number, "step_time": seconds}
        if generated:  # TRL logs num_tokens, the generated batches' running total, on these steps only
            entry |= {"completions/mean_length": 10.0, "time/generation": 6.0, "time/rewards": 1.0,
                      "num_tokens": 100 * ((number + 1) // 2)}  # fmt: skip
        else:
            entry |= {"time/generation": 0.0, "time/rewards": 0.0}
        return entry

    log = [step(1, True, 10.0), step(2, False, 4.0), step(3, True, 12.0), step(4, False, 4.0)]
    figures = bench_train.split(log)
    assert (figures["generation"], figures["rewards"], figures["tokens per completion"]) == (6.0, 1.0, 10.0)
    assert figures["forward/backward/optimizer"] == 4.0  # median of 3, 4, 5, 4
    rates = bench_train.rates(log, completions_per_step=4, num_iterations=2)
    assert rates == {"generated tokens/s": 80 / 30, "trained tokens/s": 400 / 30}
