"""The schedule study: every arm of the paper on the embedded model, same seeds and step budget, and a report.

    python benchmarks/study.py run                 # all arms, resumable; each finished arm is kept
    python benchmarks/study.py run --arms dense bpf-rl@0.2 --seeds 0   # some arms, in this order
    python benchmarks/study.py report              # table + figures from benchmarks/results/

Arms: ``dense`` and, at each target ratio, ``ptp``, ``ptp+r``, ``sft-stage``, ``bpf-rl`` and ``bpf-sft-rl``
for the MPC module, with the ``cpu-study`` preset (``--preset`` picks another). Arms whose SFT stage does
not prune (dense, ptp, ptp+r, bpf-rl) share one SFT per seed, copied into their run folders before they
start (it is the same computation). Likewise ``ptp`` resumes from the dense arm's last RL checkpoint (one
that kept its rollouts, which the post-training prune scores with), so its RL stage only prunes, and
``ptp+r`` starts from the ``ptp`` arm's finished RL stage, so it only adds the recovery. A shared stage's
clock comes with its log, so an arm's ``seconds`` are what it costs on its own. Run folders live in ``--work`` (not committed; a finished arm keeps its final models and logs,
its checkpoints are freed unless ``--keep-checkpoints``); each finished arm's ``results.json`` is summarised
into ``--results`` (default ``benchmarks/results/``) as ``<arm>-<ratio>-s<seed>.json`` with the command,
versions and seeds that produced it, and those files are committed. Give each preset its own ``--work`` and
``--results``.

With the Qwen2.5 family on a machine that has it (a GPU and the hub or its cache), the paper's study is::

    python benchmarks/study.py run --preset paper --work runs/study-paper --results benchmarks/results-paper \
        --model Qwen/Qwen2.5-3B-Instruct --ratios 0.2 0.45
    python benchmarks/study.py run --preset paper --work runs/study-paper --results benchmarks/results-paper \
        --model Qwen/Qwen2.5-1.5B-Instruct --arms dense
    python benchmarks/study.py report --results benchmarks/results-paper --figure paper_pareto.png \
        --efficiency-figure paper_efficiency.png

where the smaller dense model is the pick-a-smaller-model baseline of the removed-parameters-per-lost-point
figure (``report`` draws it whenever such a result exists).
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
from pathlib import Path

import numpy as np

from bpf_train.config import PRESETS, resolve
from bpf_train.models import EMBEDDED
from bpf_train.plots import pareto, removed_per_lost_point
from bpf_train.rewards import ROLLOUTS
from bpf_train.run import RESULTS, prepare_folder, run
from bpf_train.stages import last_checkpoint

RESULTS_DIR = Path(__file__).parent / "results"
BEHAVIORS = ("centerline", "refvel", "reverse", "smooth")
RECIPES = ("ptp", "ptp+r", "sft-stage", "bpf-rl", "bpf-sft-rl")
CHECKPOINTS = shutil.ignore_patterns("checkpoint-*")
SHARED_SFT = ("dense", "ptp", "ptp+r", "bpf-rl")
"""Recipes whose SFT stage trains without pruning, so one SFT per seed serves them all."""


def arms(ratios: list[float]) -> list[tuple[str, float]]:
    return [("dense", 0.0)] + [(recipe, ratio) for ratio in ratios for recipe in RECIPES]


def parse_arm(arm: str, parser: argparse.ArgumentParser) -> tuple[str, float]:
    """``"bpf-rl@0.2"`` -> ``("bpf-rl", 0.2)``; ``"dense"`` -> ``("dense", 0.0)``."""
    if arm == "dense":
        return ("dense", 0.0)
    recipe, _, ratio = arm.partition("@")
    try:
        target = float(ratio)
    except ValueError:
        target = None
    if recipe not in RECIPES or target is None or not 0 < target < 1:
        parser.error(
            f"arm {arm!r}: expected recipe@ratio with recipe in {', '.join(RECIPES)} and 0 < ratio < 1"
        )
    return (recipe, target)


def name(recipe: str, ratio: float, seed: int, model_tag: str) -> str:
    return f"{model_tag}{recipe}-{ratio:g}-s{seed}"


def _share(recipe: str, dense: Path, ptp: Path, folder: Path) -> None:
    """Copy into a new arm's ``folder`` the stages it shares: the dense arm's SFT, and for ``ptp`` the dense
    arm's last RL checkpoint, for ``ptp+r`` the ``ptp`` arm's RL stage (only those that are finished)."""
    if recipe in SHARED_SFT[1:] and (dense / "sft" / "final").is_dir() and not (folder / "sft").exists():
        shutil.copytree(dense / "sft", folder / "sft", ignore=CHECKPOINTS)
    if (folder / "rl").exists():
        return
    if recipe == "ptp" and (dense / "rl" / "final").is_dir():
        checkpoint = last_checkpoint(dense / "rl")
        if checkpoint is not None and (checkpoint / ROLLOUTS).is_file():
            shutil.copytree(checkpoint, folder / "rl" / checkpoint.name)
    if recipe == "ptp+r" and (ptp / "rl" / "final").is_dir():
        shutil.copytree(ptp / "rl", folder / "rl", ignore=CHECKPOINTS)


def _drop_checkpoints(folder: Path, keep_last_rl: bool) -> None:
    """Free a finished arm's checkpoints (about 1.5 GB each for SmolLM2 with AdamW state); the final models,
    logs and results stay. The dense arm keeps its last RL checkpoint, which ``ptp`` resumes from."""
    keep = last_checkpoint(folder / "rl") if keep_last_rl else None
    for checkpoint in folder.glob("*/checkpoint-*"):
        if checkpoint != keep:
            shutil.rmtree(checkpoint)


def run_arm(recipe: str, ratio: float, seed: int, args) -> Path:
    tag = "" if args.model == EMBEDDED else args.model.replace("/", "_") + "-"
    out = args.results / f"{name(recipe, ratio, seed, tag)}.json"
    if out.is_file():
        print(f"{out.name}: done")
        return out
    folder = args.work / name(recipe, ratio, seed, tag)
    config = resolve(
        args.preset,
        overrides={
            "recipe": recipe,
            "target": ratio,
            "seed": seed,
            "run_dir": str(folder),
            "model": args.model,
        },
    )
    dense = args.work / name("dense", 0.0, seed, tag)
    if not (folder / RESULTS).is_file():
        prepare_folder(config)
        _share(recipe, dense, args.work / name("ptp", ratio, seed, tag), folder)
        run(config)
    if not args.keep_checkpoints:
        _drop_checkpoints(folder, keep_last_rl=recipe == "dense")
    results = json.loads((folder / RESULTS).read_text())
    summary = {
        key: results[key]
        for key in (
            "module",
            "recipe",
            "target",
            "seed",
            "model",
            "params",
            "params_dense",
            "pruning",
            "seconds",
            "versions",
            "config",
        )
    }
    summary["eval"] = {k: v for k, v in results["eval"].items() if k != "episodes"}
    summary["command"] = " ".join(sys.argv)
    args.results.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(summary, indent=1, default=str))
    return out


def _short(model: str) -> str:
    return model.split(":")[-1].split("/")[-1]


def report(paths: list[Path], figure: Path, efficiency_figure: Path) -> str:
    """The markdown table of every arm (mean over seeds) and the two figures.

    "M removed per lost point" is the paper's efficiency measure: parameters removed (millions) per point
    of AvgImprove lost against the dense arm of the same model; for a smaller dense model, against the
    largest dense model in the results (the pick-a-smaller-model baseline).
    """
    groups: dict[tuple[str, str, float], list[dict]] = {}
    for path in paths:
        result = json.loads(path.read_text())
        groups.setdefault((result["model"], result["recipe"], result["target"]), []).append(result)
    score = {arm: np.array([g["eval"]["avg_improve"] for g in group]) for arm, group in groups.items()}
    params = {arm: float(np.mean([g["params"] for g in group])) for arm, group in groups.items()}
    dense = {arm[0]: arm for arm in groups if arm[1] == "dense"}
    largest = max(dense, key=lambda model: params[dense[model]], default=None)

    def removed_per_point(arm) -> float | None:
        model, recipe, _ = arm
        reference = dense.get(largest if recipe == "dense" else model)
        if reference is None or reference == arm:
            return None
        lost = score[reference].mean() - score[arm].mean()
        return (params[reference] - params[arm]) / 1e6 / lost if lost > 0 else math.inf

    lines = [
        "| model | arm | target | seeds | parameters (M) | AvgImprove % (mean ± sd) | "
        "M removed per lost point | E_c | E_v | E_r | E_s | parse % | tokens |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    order = {r: i for i, r in enumerate(("dense", *RECIPES))}
    bars = []
    for arm in sorted(groups, key=lambda a: (-params[dense.get(a[0], a)], a[2], order.get(a[1], 99))):
        model, recipe, target = arm
        group, scores = groups[arm], score[arm]
        errors = [  # over the runs in which some answer parsed; none is '-'
            np.mean(
                [e for g in group if not np.isnan(e := g["eval"]["per_behavior"][b]["error"])] or [np.nan]
            )
            for b in BEHAVIORS
        ]
        spread = f"{scores.std(ddof=1):.1f}" if len(scores) > 1 else "-"
        efficiency = removed_per_point(arm)
        if efficiency is not None and math.isfinite(efficiency):
            label = f"{_short(model)}\n{recipe} {target:.0%}" if len(dense) > 1 else f"{recipe}\n{target:.0%}"
            bars.append((label, recipe, efficiency))
        lines.append(
            f"| {_short(model)} | {recipe} | {target:g} | {len(group)} | {params[arm] / 1e6:.1f} | "
            f"{scores.mean():.1f} ± {spread} | "
            + ("-" if efficiency is None else "no loss" if math.isinf(efficiency) else f"{efficiency:.2f}")
            + " | "
            + " | ".join("-" if np.isnan(e) else f"{e:.3f}" for e in errors)
            + f" | {100 * np.mean([g['eval']['parse_rate'] for g in group]):.0f} | "
            f"{np.mean([g['eval']['tokens_per_answer'] for g in group]):.0f} |"
        )
    pareto(paths, figure, title="Schedule study: parameters vs AvgImprove (MPC module)")
    if bars:
        removed_per_lost_point(bars, efficiency_figure)
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("action", choices=("run", "report"))
    parser.add_argument(
        "--arms", nargs="*", help="recipe@ratio (or dense), run in this order; default: all arms"
    )
    parser.add_argument("--ratios", type=float, nargs="+", default=[0.2, 0.45])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--model", default=EMBEDDED)
    parser.add_argument("--preset", default="cpu-study", choices=tuple(PRESETS))
    parser.add_argument("--work", type=Path, default=Path("runs/study"), help="run folders (checkpoints)")
    parser.add_argument("--results", type=Path, default=RESULTS_DIR, help="finished arms' summaries")
    parser.add_argument(
        "--keep-checkpoints", action="store_true", help="keep finished arms' checkpoints (default: freed)"
    )
    parser.add_argument("--figure", type=Path, default=Path("docs/study_pareto.png"))
    parser.add_argument("--efficiency-figure", type=Path, default=Path("docs/study_efficiency.png"))
    args = parser.parse_args()
    if args.action == "report":
        print(report(sorted(args.results.glob("*.json")), args.figure, args.efficiency_figure))
        return
    chosen = arms(args.ratios)
    if args.arms:
        chosen = [parse_arm(arm, parser) for arm in args.arms]
    for seed in args.seeds:
        for recipe, ratio in chosen:
            print(run_arm(recipe, ratio, seed, args))


if __name__ == "__main__":
    main()
