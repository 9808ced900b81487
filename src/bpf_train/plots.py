"""The run's pictures: RL reward curves with the pruning events marked, and the paper's Pareto and
removed-parameters-per-lost-point figures."""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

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
    """Parameters vs AvgImprove (MPC) or accuracy (decision) of runs: per model, recipe and target the mean over
    its runs (seeds) with a ± sd bar, each run a faint point; the recipes at one size side by side, the size's
    target on the x axis, the front of means no smaller and better arm beats dashed. Scores below -100 (the
    MPC floor is -400) are drawn on a log scale."""
    groups: dict[tuple, list[tuple[float, float]]] = {}
    decision = False
    for path in results_files:
        results = json.loads(Path(path).read_text())
        evaluation = results["eval"]
        decision = "avg_improve" not in evaluation
        score = 100 * evaluation["accuracy"] if decision else evaluation["avg_improve"]
        key = (results.get("model"), results["recipe"], results["target"])
        groups.setdefault(key, []).append((results["params"] / 1e6, score))
    figure = Figure(figsize=(8.8, 4.8))
    axes = figure.add_subplot()
    sizes = sorted({round(_mean(p for p, _ in runs), 1) for runs in groups.values()})
    dodge = 0.012 * ((sizes[-1] - sizes[0]) or sizes[0])
    recipes = [r for r in RECIPE_STYLE if any(key[1] == r for key in groups)]
    recipes += sorted({key[1] for key in groups} - set(recipes))
    means = []
    for (_, recipe, _), runs in groups.items():
        colour, marker = RECIPE_STYLE.get(recipe, ("grey", "x"))
        params, scores = _mean(p for p, _ in runs), [score for _, score in runs]
        x = params + dodge * (recipes.index(recipe) - (len(recipes) - 1) / 2)
        axes.scatter([x] * len(scores), scores, color=colour, marker=marker, s=18, alpha=0.4, linewidths=0)
        axes.errorbar(x, _mean(scores), yerr=_sd(scores) or None, fmt=marker, color=colour, markersize=6,
                      capsize=3, elinewidth=1.2)  # fmt: skip
        means.append({"params": params, "x": x, "score": _mean(scores)})
    front = sorted((p for p in means if not any(_dominates(q, p, "params") for q in means)),
                   key=lambda p: p["params"])  # fmt: skip
    axes.plot([p["x"] for p in front], [p["score"] for p in front], color="grey", linestyle="--",
              linewidth=1, zorder=0)  # fmt: skip
    handles = [Line2D([], [], color=RECIPE_STYLE.get(r, ("grey", "x"))[0], marker=RECIPE_STYLE.get(r, ("grey", "x"))[1],
                      linestyle="", label=r) for r in recipes]  # fmt: skip
    handles += [
        Line2D([], [], color="grey", marker="o", alpha=0.3, linestyle="", markersize=4, label="one seed"),
        Line2D([], [], color="grey", linestyle="--", linewidth=1, label="front of the means"),
    ]
    axes.legend(handles=handles, fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ticks = {}
    for model, recipe, target in groups:
        size = round(_mean(p for p, _ in groups[(model, recipe, target)]), 1)
        name = "dense" if recipe == "dense" else f"{target:.0%}"
        if len({key[0] for key in groups}) > 1 and recipe == "dense":
            name = str(model).split("/")[-1]
        ticks.setdefault(size, set()).add(name)
    axes.set_xticks(list(ticks), [f"{size:g}\n{' / '.join(sorted(names))}" for size, names in ticks.items()],
                    fontsize=7)  # fmt: skip
    low = min(score for runs in groups.values() for _, score in runs)
    if low < -100:
        axes.set_yscale("symlog", linthresh=100, linscale=1.2)
        shown = [-400, -200, -100, 0, 50, 100]
        axes.set_yticks([v for v in shown if v >= low - 50], [f"{v:g}" for v in shown if v >= low - 50])
    axes.margins(x=0.06, y=0.08)
    axes.set_xlabel("parameters (M) and target")
    what = "decision accuracy (%)" if decision else "AvgImprove (%)"
    axes.set_ylabel(what + (", log below -100" if low < -100 else "") + "; mean ± sd over seeds")
    axes.set_title(title, fontsize=10)
    axes.grid(alpha=0.3)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    return _save(figure, out)


@dataclass
class Efficiency:
    """One arm's parameters removed (millions) per point lost against its dense model: ``value`` from the mean
    scores, ``low`` and ``high`` at the loss ± its sd over seeds, ``seeds`` each seed's own (paired with the
    dense run of that seed); ``math.inf`` where nothing was lost."""

    label: str
    recipe: str
    value: float
    low: float
    high: float
    seeds: list[float] = field(default_factory=list)


def removed_per_lost_point(bars: list[Efficiency], out: Path) -> Path:
    """Bars of parameters removed per point lost, one per arm, with the range its seeds' spread gives and each
    seed as a faint point; an infinite value (no loss) is a hatched bar above the others, marked "no loss"."""
    figure = Figure(figsize=(max(4.0, 0.6 * len(bars) + 1.5), 4.0))
    axes = figure.add_subplot()
    top = 1.15 * max((bar.value for bar in bars if math.isfinite(bar.value)), default=1.0)

    def clip(value: float) -> float:
        return min(value, top)

    for i, bar in enumerate(bars):
        colour = RECIPE_STYLE.get(bar.recipe, ("grey", "x"))[0]
        drawn = axes.bar(i, clip(bar.value), color=colour, alpha=0.75)[0]
        if not math.isfinite(bar.value):
            drawn.set_hatch("//")
            axes.text(i, top, "no loss", ha="center", va="bottom", fontsize=7)
        if bar.low != bar.high:
            axes.plot([i, i], [clip(bar.low), clip(bar.high)], color="black", linewidth=1.2)
            axes.plot([i - 0.12, i + 0.12], [clip(bar.low)] * 2, color="black", linewidth=1.2)
            if bar.high <= top:
                axes.plot([i - 0.12, i + 0.12], [bar.high] * 2, color="black", linewidth=1.2)
        offsets = [
            0.25 * (k - (len(bar.seeds) - 1) / 2) / max(1, len(bar.seeds) - 1) for k in range(len(bar.seeds))
        ]
        for offset, value in zip(offsets, bar.seeds, strict=True):
            axes.scatter(i + offset, clip(value), color="black", s=12, alpha=0.35, linewidths=0,
                         marker="^" if value > top else "o")  # fmt: skip
    axes.set_xticks(range(len(bars)), [bar.label for bar in bars], fontsize=7)
    axes.set_ylim(0, top * 1.08)
    axes.set_ylabel("M parameters removed per lost point")
    axes.set_title("Removed per lost point (higher is better); whisker: at the loss ± its sd over seeds; dot: one "
                   "seed (a triangle: above the axis)", fontsize=9)  # fmt: skip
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
    ``latency`` (seconds; a point without one is left off that panel), ``score`` and their ``*_sd`` over seeds,
    ``seeds`` (each seed's score, drawn faint); the non-dominated pairs are joined."""
    figure = Figure(figsize=(10.0, 4.4))
    for axes, key, xlabel in zip(
        figure.subplots(1, 2, sharey=True),
        ("params", "latency"),
        ("parameters of both modules (M)", latency_label),
        strict=True,
    ):
        drawn = sorted((p for p in points if p.get(key) is not None), key=lambda p: p[key])
        for p in drawn:
            seeds = p.get("seeds", [])
            axes.scatter([p[key]] * len(seeds), seeds, color="tab:blue", s=14, alpha=0.3, linewidths=0)
            axes.errorbar(
                p[key], p["score"], xerr=p.get(f"{key}_sd") or None, yerr=p.get("score_sd") or None,
                fmt="D", color="tab:blue", capsize=3,
            )  # fmt: skip
        front = [p for p in drawn if not any(_dominates(q, p, key) for q in drawn)]  # drawn is sorted along x
        axes.plot(
            [p[key] for p in front], [p["score"] for p in front], color="grey", linestyle="--", linewidth=1
        )
        axes.margins(x=0.12, y=0.08)
        axes.set_xlabel(xlabel)
        axes.grid(alpha=0.3)
        _label(axes, [(p[key], p["score"]) for p in drawn], [p["label"] for p in drawn])
    figure.axes[0].set_ylabel("end-to-end AvgImprove (%), mean ± sd")
    figure.axes[1].legend(
        handles=[
            Line2D([], [], color="tab:blue", marker="D", linestyle="", label="pair, mean ± sd over seeds"),
            Line2D(
                [], [], color="tab:blue", marker="o", alpha=0.3, linestyle="", markersize=4, label="one seed"
            ),
            Line2D([], [], color="grey", linestyle="--", linewidth=1, label="Pareto front"),
        ],
        fontsize=7,
        loc="lower right",
    )
    figure.suptitle(title)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    return _save(figure, out)


def _label(axes, xy: list[tuple[float, float]], texts: list[str]) -> None:
    """Annotate each point with its text where the label overlaps no other label: the first free place among a
    few around the point (right, left, above, below, then further out)."""
    canvas = FigureCanvasAgg(axes.figure)
    axes.figure.tight_layout()
    renderer = canvas.get_renderer()
    places = [(5, 4, "left", "bottom"), (5, -4, "left", "top"), (-5, 4, "right", "bottom"),
              (-5, -4, "right", "top"), (5, 14, "left", "bottom"), (5, -14, "left", "top"),
              (-5, 14, "right", "bottom"), (-5, -14, "right", "top"), (5, 26, "left", "bottom"),
              (5, -26, "left", "top")]  # fmt: skip
    taken = []
    for (x, y), text in zip(xy, texts, strict=True):
        for dx, dy, ha, va in places:
            note = axes.annotate(
                text, (x, y), xytext=(dx, dy), textcoords="offset points", fontsize=7, ha=ha, va=va
            )
            box = note.get_window_extent(renderer).expanded(1.05, 1.1)
            if not any(box.overlaps(other) for other in taken) and axes.bbox.contains(box.x0, box.y0) and \
                    axes.bbox.contains(box.x1, box.y1):  # fmt: skip
                taken.append(box)
                break
            note.remove()
        else:
            note = axes.annotate(text, (x, y), xytext=places[0][:2], textcoords="offset points", fontsize=7)
            taken.append(note.get_window_extent(renderer))


def _mean(values) -> float:
    values = list(values)
    return sum(values) / len(values)


def _sd(values: list[float]) -> float:
    """The sample standard deviation (0 for fewer than two values)."""
    if len(values) < 2:
        return 0.0
    mean = _mean(values)
    return math.sqrt(sum((v - mean) ** 2 for v in values) / (len(values) - 1))


def _dominates(q: dict, p: dict, key: str) -> bool:
    """``q`` is at least as small in ``key`` and as good in score as ``p``, and better in one."""
    return q[key] <= p[key] and q["score"] >= p["score"] and (q[key] < p[key] or q["score"] > p["score"])
