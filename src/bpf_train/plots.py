"""The run's pictures: RL reward curves with the pruning events marked, and the paper's Pareto and
removed-parameters-per-lost-point figures."""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from pathlib import Path

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

RECIPE_STYLE = {
    "dense": ("black", "s"),
    "ptp": ("tab:orange", "o"),
    "ptp+r": ("tab:red", "o"),
    "sft-stage": ("tab:green", "^"),
    "bpf-rl": ("tab:purple", "D"),
    "bpf-sft-rl": ("tab:blue", "D"),
}
"""Colour and marker of each recipe (the paper's colours where it has them)."""


def _save(figure: Figure, path: Path) -> Path:
    FigureCanvasAgg(figure)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    return path


def reward_curve(folder: Path) -> Path | None:
    """``reward_curve.png`` of a run: mean reward per GRPO step (RL then recovery), pruning events marked."""
    folder = Path(folder)
    points, events, offset = [], [], 0
    for stage in ("rl", "recovery"):
        log_path = folder / stage / "log.json"
        if not log_path.is_file():
            continue
        log = json.loads(log_path.read_text())
        steps = [entry["step"] for entry in log if "reward" in entry]
        points += [(offset + entry["step"], entry["reward"]) for entry in log if "reward" in entry]
        events += [(offset + entry["step"], entry["prune/ratio"]) for entry in log if "prune/ratio" in entry]
        offset += max(steps, default=0)
    if not points:
        return None
    figure = Figure(figsize=(6.4, 3.6))
    axes = figure.add_subplot()
    axes.plot(*zip(*points, strict=True), color="tab:blue", label="mean reward")
    for step, ratio in events:
        axes.axvline(step, color="tab:red", linestyle="--", linewidth=1)
        axes.annotate(
            f"{ratio:.0%}", (step, axes.get_ylim()[1]), color="tab:red", fontsize=8, ha="left", va="top"
        )
    axes.set_xlabel("GRPO step")
    axes.set_ylabel("reward")
    axes.set_title(folder.name)
    return _save(figure, folder / "reward_curve.png")


def pareto(results_files: Iterable[Path], out: Path, title: str = "Control adaptability vs size") -> Path:
    """Parameters vs AvgImprove (MPC) or accuracy (decision) of runs, one marker style per recipe."""
    figure = Figure(figsize=(6.4, 4.4))
    axes = figure.add_subplot()
    seen, decision = set(), False
    for path in results_files:
        results = json.loads(Path(path).read_text())
        colour, marker = RECIPE_STYLE.get(results["recipe"], ("grey", "x"))
        evaluation = results["eval"]
        decision = "avg_improve" not in evaluation
        score = 100 * evaluation["accuracy"] if decision else evaluation["avg_improve"]
        label = results["recipe"] if results["recipe"] not in seen else None
        seen.add(results["recipe"])
        # Open markers, each recipe its own size: recipes that land on the same point stay visible as rings.
        rank = list(RECIPE_STYLE).index(results["recipe"]) if results["recipe"] in RECIPE_STYLE else 0
        size = (5 + 3.5 * (len(RECIPE_STYLE) - rank)) ** 2  # marker area in points^2
        axes.scatter(
            results["params"] / 1e6, score, facecolors="none", edgecolors=colour, linewidths=1.6,
            marker=marker, label=label, s=size,
        )  # fmt: skip
        axes.annotate(
            f"{results['target']:.0%}",
            (results["params"] / 1e6, score),
            fontsize=7,
            xytext=(3, 3),
            textcoords="offset points",
        )
    axes.margins(0.1)  # room for the largest rings
    axes.set_xlabel("parameters (M)")
    axes.set_ylabel("decision accuracy (%)" if decision else "AvgImprove (%)")
    axes.set_title(title)
    for handle in axes.legend(fontsize=8).legend_handles:
        handle.set_sizes([40])
    axes.grid(alpha=0.3)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    return _save(figure, out)


def removed_per_lost_point(bars: list[tuple[str, str, float]], out: Path) -> Path:
    """Bars of parameters removed (millions) per AvgImprove point lost, one (label, recipe, value) per arm; an
    infinite value (an arm that lost nothing) is a hatched bar above the others, marked "no loss"."""
    figure = Figure(figsize=(max(4.0, 0.9 * len(bars) + 1.5), 3.8))
    axes = figure.add_subplot()
    labels, recipes, values = zip(*bars, strict=True)
    top = 1.15 * max((v for v in values if math.isfinite(v)), default=1.0)
    drawn = axes.bar(range(len(bars)), [v if math.isfinite(v) else top for v in values],
                     color=[RECIPE_STYLE.get(r, ("grey", "x"))[0] for r in recipes])  # fmt: skip
    for i, (bar, value) in enumerate(zip(drawn, values, strict=True)):
        if not math.isfinite(value):
            bar.set_hatch("//")
            axes.text(i, top, "no loss", ha="center", va="bottom", fontsize=7)
    axes.set_xticks(range(len(bars)), labels, fontsize=7)
    axes.set_ylabel("M parameters removed per lost point")
    axes.set_title("Removed per lost point (higher is better)")
    axes.grid(alpha=0.3, axis="y")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    return _save(figure, out)


def cascade_pareto(
    points: list[dict],
    out: Path,
    title: str = "Decision -> MPC cascade",
    latency_label: str = "end-to-end latency on llama.cpp (s)",
) -> Path:
    """The cascade's Pareto figure (the paper's Figs. 5-6): parameters of both modules vs end-to-end AvgImprove,
    and end-to-end latency vs AvgImprove. One point per pruning pair: ``label``, ``params`` (millions),
    ``latency`` (seconds; a point without one is left off that panel), ``score`` and their ``*_sd`` over seeds;
    the non-dominated pairs are joined."""
    figure = Figure(figsize=(10.0, 4.2))
    for axes, key, xlabel in zip(
        figure.subplots(1, 2, sharey=True),
        ("params", "latency"),
        ("parameters of both modules (M)", latency_label),
        strict=True,
    ):
        drawn = sorted((p for p in points if p.get(key) is not None), key=lambda p: p[key])
        for i, p in enumerate(drawn):
            axes.errorbar(
                p[key], p["score"], xerr=p.get(f"{key}_sd") or None, yerr=p.get("score_sd") or None,
                fmt="D", color="tab:blue", capsize=3,
            )  # fmt: skip
            axes.annotate(
                p["label"],
                (p[key], p["score"]),
                fontsize=8,
                xytext=(4, 4 if i % 2 else -10),
                textcoords="offset points",
            )  # neighbours along x labelled above and below, so that close points stay readable
        front = [p for p in drawn if not any(_dominates(q, p, key) for q in drawn)]  # drawn is sorted along x
        axes.plot([p[key] for p in front], [p["score"] for p in front], color="tab:blue", alpha=0.4)
        axes.set_xlabel(xlabel)
        axes.grid(alpha=0.3)
    figure.axes[0].set_ylabel("end-to-end AvgImprove (%)")
    figure.suptitle(title)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    return _save(figure, out)


def _dominates(q: dict, p: dict, key: str) -> bool:
    """``q`` is at least as small in ``key`` and as good in score as ``p``, and better in one."""
    return q[key] <= p[key] and q["score"] >= p["score"] and (q[key] < p[key] or q["score"] > p["score"])
