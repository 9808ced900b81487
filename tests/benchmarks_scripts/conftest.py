"""The benchmark scripts import each other as top-level modules (``python benchmarks/x.py`` puts their folder on
the path); their tests import them the same way."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
