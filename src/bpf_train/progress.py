"""Rich progress bars for the long phases of a run, and the run's summary table."""

from __future__ import annotations

import contextlib
from collections.abc import Iterable, Iterator

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.table import Table
from transformers import TrainerCallback

console = Console(stderr=True)


def _progress() -> Progress:
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        TextColumn("{task.fields[status]}"),
        console=console,
        transient=False,
    )


def track(items: Iterable, total: int, description: str) -> Iterator:
    """Iterate ``items`` with a progress bar."""
    with _progress() as progress:
        task = progress.add_task(description, total=total, status="")
        for item in items:
            yield item
            progress.advance(task)


class RichProgress(TrainerCallback):
    """A progress bar over a trainer's steps, showing the latest loss, reward and pruning ratio."""

    KEYS = ("loss", "reward", "prune/ratio")

    def __init__(self, description: str):
        self.description = description
        self._stack = contextlib.ExitStack()
        self._task = None
        self._status: dict[str, float] = {}

    def on_train_begin(self, args, state, control, **kwargs):
        self.progress = self._stack.enter_context(_progress())
        self._task = self.progress.add_task(
            self.description, total=state.max_steps, completed=state.global_step, status=""
        )

    def on_log(self, args, state, control, logs=None, **kwargs):
        for key in self.KEYS:
            if logs and key in logs:
                self._status[key] = logs[key]
        if self._task is not None:
            status = "  ".join(f"{k} {v:.3g}" for k, v in self._status.items())
            self.progress.update(self._task, status=status)

    def on_step_end(self, args, state, control, **kwargs):
        if self._task is not None:
            self.progress.update(self._task, completed=state.global_step)

    def on_train_end(self, args, state, control, **kwargs):
        self._stack.close()
        self._task = None


def summary_table(results: dict) -> Table:
    """The end-of-run table: sizes, AvgImprove and per-behaviour errors (or decision accuracy)."""
    table = Table(title=f"{results['module']} / {results['recipe']} / target {results['target']:g}")
    table.add_column("metric")
    table.add_column("value", justify="right")
    table.add_row(
        "parameters",
        f"{results['params']:,} ({100 * results['params'] / results['params_dense']:.1f}% of dense)",
    )
    evaluation = results["eval"]
    if results["module"] == "mpc":
        table.add_row("AvgImprove", f"{evaluation['avg_improve']:.1f}%")
        for name, row in evaluation["per_behavior"].items():
            table.add_row(
                f"  {row['error_name']} ({name})", f"{row['error']:.3f} (default {row['default_error']:.3f})"
            )
        table.add_row("parse rate", f"{100 * evaluation['parse_rate']:.0f}%")
    else:
        table.add_row("decision accuracy", f"{100 * evaluation['accuracy']:.1f}%")
        table.add_row("format rate", f"{100 * evaluation['format_rate']:.0f}%")
        table.add_row(
            "answers 'adhering'",
            f"{100 * evaluation['answers_adhering']:.0f}% (labels {100 * evaluation['labels_adhering']:.0f}%)",
        )
    table.add_row("tokens per answer", f"{evaluation['tokens_per_answer']:.1f}")
    for stage, seconds in results["seconds"].items():
        table.add_row(f"time {stage}", f"{seconds:.0f} s")
    return table
