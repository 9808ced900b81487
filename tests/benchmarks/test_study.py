"""The schedule study's report: arms grouped over seeds, the paper's efficiency measure, the figures."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

SCRIPT = Path(__file__).parents[2] / "benchmarks" / "study.py"


@pytest.fixture(scope="module")
def study():
    spec = importlib.util.spec_from_file_location("study", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def result(folder: Path, model: str, recipe: str, target: float, seed: int, params: float, score: float):
    behavior = {"error": 0.5, "default_error": 1.0, "improvement": 0.5}
    summary = {
        "model": model, "recipe": recipe, "target": target, "seed": seed, "params": params,
        "eval": {"avg_improve": score, "parse_rate": 1.0, "tokens_per_answer": 80.0,
                 "per_behavior": dict.fromkeys(("centerline", "refvel", "reverse", "smooth"), behavior)},
    }  # fmt: skip
    path = folder / f"{model}-{recipe}-{target}-s{seed}.json"
    path.write_text(json.dumps(summary))
    return path


def test_report_averages_seeds_and_measures_removed_parameters_per_lost_point(tmp_path, study):
    paths = [
        result(tmp_path, "big", "dense", 0.0, 0, 100e6, 40.0),
        result(tmp_path, "big", "ptp", 0.2, 0, 80e6, 28.0),
        result(tmp_path, "big", "ptp", 0.2, 1, 80e6, 32.0),
        result(tmp_path, "big", "bpf-rl", 0.2, 0, 80e6, 45.0),
        result(tmp_path, "small", "dense", 0.0, 0, 50e6, 20.0),
    ]
    table = study.report(paths, tmp_path / "pareto.png", tmp_path / "efficiency.png")
    rows = {tuple(cell.strip() for cell in line.split("|")[1:4]): line for line in table.splitlines()[2:]}
    assert "| 30.0 ± 2.8 | 2.00 |" in rows[("big", "ptp", "0.2")]  # 20 M removed for 10 points lost
    assert "| no loss |" in rows[("big", "bpf-rl", "0.2")]
    assert "| 20.0 ± - | 2.50 |" in rows[("small", "dense", "0")]  # the pick-a-smaller-model baseline
    assert "| 40.0 ± - | - |" in rows[("big", "dense", "0")]
    assert next(iter(rows)) == ("big", "dense", "0")
    assert (tmp_path / "pareto.png").is_file() and (tmp_path / "efficiency.png").is_file()


def test_a_malformed_arm_is_refused_by_name(study, monkeypatch, capsys):
    monkeypatch.setattr("sys.argv", ["study.py", "run", "--arms", "bpf-rl@1.5"])
    with pytest.raises(SystemExit):
        study.main()
    assert "arm 'bpf-rl@1.5'" in capsys.readouterr().err
