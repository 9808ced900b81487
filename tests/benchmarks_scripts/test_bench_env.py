"""bench_env.py renders its saved measurement into docs/env.md's table, in the format the page shows, and
--from-results rewrites only that block."""

from __future__ import annotations

import json

import bench_env

# (command, reset s, warm s, env / simulate, async evals/s): the page's rows
ROWS = [
    ("Stay directly on the middle of the track", 0.029, 0.258, 1.02, 10.7),
    ("Set the driving speed to 3.5 m/s", 0.039, 0.227, 1.01, 11.9),
    ("Please set the driving speed to 1.25 m/s", 0.039, 0.225, 0.99, 10.7),
    ("Reverse the vehicle", 0.025, 0.146, 1.02, 12.4),
    ("Drive smoothly", 0.025, 0.151, 1.01, 10.9),
]
RECORD = {
    "track": "grand_tour", "repeats": 3, "parse_10mb_s": 0.0512,
    "commands": [
        {"command": text, "reset_s": reset, "cold_s": 2 * warm, "warm_s": warm, "warm_cpu_s": warm,
         "simulate_s": (reset + warm) / ratio, "async_evals_per_s": rate}
        for text, reset, warm, ratio, rate in ROWS
    ],
    "conditions": [{"command": "Drive smoothly", "off": 5.0, "on": 5.1, "on_drawn_tracks": 4.2}],
}  # fmt: skip
TABLE = """\
| command | reset s | warm step s | env / simulate | evals/s, 1 core | evals/s, async x2 |
|---|---:|---:|---:|---:|---:|
| Stay directly on the middle of the track | 0.029 | 0.258 | 1.02 | 3.5 | 10.7 |
| Set the driving speed to 3.5 m/s | 0.039 | 0.227 | 1.01 | 3.8 | 11.9 |
| Please set the driving speed to 1.25 m/s | 0.039 | 0.225 | 0.99 | 3.8 | 10.7 |
| Reverse the vehicle | 0.025 | 0.146 | 1.02 | 5.8 | 12.4 |
| Drive smoothly | 0.025 | 0.151 | 1.01 | 5.7 | 10.9 |

Median warm step over all evaluation behaviours and speeds: **0.225 s** (target 0.3 s); parsing a 10 MB answer: \
0.05 s."""


def test_page_table_reproduces_the_pages_format():
    assert bench_env.page_table(RECORD) == TABLE


def test_from_results_rewrites_only_the_block_and_prints_the_console_tables(tmp_path, capsys):
    saved, page = tmp_path / "bench_env.json", tmp_path / "env.md"
    saved.write_text(json.dumps(RECORD))
    page.write_text("intro\n\n<!-- bench_env:begin -->\nold table\n<!-- bench_env:end -->\n\nafter\n")
    bench_env.main(["--from-results", "--results", str(saved), "--page", str(page)])
    assert page.read_text() == f"intro\n\n<!-- bench_env:begin -->\n{TABLE}\n<!-- bench_env:end -->\n\nafter\n"
    out = capsys.readouterr().out
    assert "median warm step (CPU time) over all behaviours and speeds: 0.225 s (meets the 0.3 s target)" in out
    assert "median on/off over all commands: 1.020 (meets the 0.9x target)" in out
