"""The benchmarks' tests train on the tiny model of ``tests/bpf_train`` (its fixtures, loaded from there)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

_spec = importlib.util.spec_from_file_location(
    "bpf_train_fixtures", Path(__file__).parents[1] / "bpf_train" / "conftest.py"
)
_fixtures = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_fixtures)

tiny_model_dir = _fixtures.tiny_model_dir
empty_teacher_cache = _fixtures.empty_teacher_cache
