"""What the benchmark scripts share: a results JSON that names its command and versions, and the tables
rendered from it into the script's docs page (``bpf_train.pages.write_block``).

A script measures, saves the measurement with :func:`save`, and renders its tables from that saved record
with :func:`publish`; ``--from-results`` renders the committed record again without measuring.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path

from bpf_train.models import EMBEDDED
from bpf_train.pages import write_block
from bpf_train.run import _versions

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
DOCS = ROOT / "docs"


def add_arguments(
    parser: argparse.ArgumentParser,
    results: Path,
    page: Path,
    *,
    results_help: str = "where the measurement is saved as JSON, and what --from-results reads",
) -> None:
    """``--results`` (default ``results``), ``--page`` (default ``page``), ``--no-page`` and ``--from-results``."""
    parser.add_argument("--results", type=Path, default=results, help=results_help)
    parser.add_argument(
        "--page", type=Path, default=page,
        help="Markdown page the tables are written into, between their <!-- name:begin/end --> markers",
    )  # fmt: skip
    parser.add_argument("--no-page", action="store_true", help="print the tables only")
    parser.add_argument(
        "--from-results", action="store_true",
        help="measure nothing: render the tables from the saved --results again",
    )  # fmt: skip


def add_model_arguments(parser: argparse.ArgumentParser, *, rows_help: str, tokens_help: str) -> None:
    """The options of a timing run on one model: ``--model``, ``--rows``, ``--tokens``, ``--repeats``,
    ``--threads``."""
    parser.add_argument(
        "--model", default=EMBEDDED, help="a model spec, or a folder saved by bpf_prune / a run"
    )
    parser.add_argument("--rows", type=int, default=4, help=rows_help)
    parser.add_argument("--tokens", type=int, default=82, help=tokens_help)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)


def save(path: Path, measurement: dict) -> dict:
    """Write ``measurement`` with the command line, package versions, load average and UTC time to ``path``;
    return the record as written."""
    record = {
        **measurement,
        "command": " ".join(["python", *sys.argv]),
        "versions": _versions(),
        "load_average": os.getloadavg()[0],
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record, indent=1) + "\n")
    print(f"\nsaved {path}")
    return record


def load(path: Path) -> dict:
    """The record saved at ``path``; exits with a message naming the path if there is none."""
    path = Path(path)
    if not path.is_file():
        raise SystemExit(f"{path}: no saved results; run the script without --from-results to measure them")
    return json.loads(path.read_text())


def measured(args: argparse.Namespace, measure: Callable[[], dict]) -> dict:
    """The saved record with ``--from-results``; otherwise ``measure()``, saved to ``--results``."""
    return load(args.results) if args.from_results else save(args.results, measure())


def publish(args: argparse.Namespace, blocks: dict[str, str]) -> None:
    """Print each block's Markdown and, unless ``--no-page``, write it into ``--page`` between its markers."""
    for markdown in blocks.values():
        print(f"\n{markdown}")
    if blocks and not args.no_page:
        for name, markdown in blocks.items():
            write_block(args.page, name, markdown)
        print(f"\nwrote {', '.join(blocks)} into {args.page}")
