"""The schedule study: every arm of the paper on the embedded model, same seeds and step budget, and a report.

    python benchmarks/study.py run                 # all arms, resumable; each finished arm is kept
    python benchmarks/study.py run --arms bpf-rl@0.2 dense --seeds 0
    python benchmarks/study.py report              # table + Pareto figure from benchmarks/results/

Arms: ``dense`` and, at each target ratio, ``ptp``, ``ptp+r``, ``sft-stage``, ``bpf-rl`` and ``bpf-sft-rl``
for the MPC module, with the ``cpu-study`` preset. Arms whose SFT stage does not prune (dense, ptp, ptp+r,
bpf-rl) share one SFT per seed, copied into their run folders before they start (it is the same
computation). Likewise ``ptp`` resumes from the dense arm's last RL checkpoint (one that kept its rollouts,
which the post-training prune scores with), so its RL stage only prunes, and ``ptp+r`` starts from the
``ptp`` arm's finished RL stage, so it only adds the recovery (their ``seconds`` show that). Run folders live in ``--work`` (checkpoints, not committed); each finished arm's
``results.json`` is summarised into ``benchmarks/results/<arm>-<ratio>-s<seed>.json`` with the command,
versions and seeds that produced it, and those files are committed.

With the Qwen2.5 family on a machine that has it, ``--model Qwen/Qwen2.5-3B-Instruct`` runs the same study,
and the dense ``--model Qwen/Qwen2.5-1.5B-Instruct`` arm gives the smaller-dense-model baseline of the
paper's removed-parameters-per-lost-point figure (``report`` draws it when such a result exists).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np

from bpf_train.config import resolve
from bpf_train.plots import pareto
from bpf_train.rewards import ROLLOUTS
from bpf_train.run import RESULTS, prepare_folder, run
from bpf_train.stages import last_checkpoint

RESULTS_DIR = Path(__file__).parent / "results"
RECIPES = ("ptp", "ptp+r", "sft-stage", "bpf-rl", "bpf-sft-rl")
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


def _share_rl(recipe: str, dense: Path, ptp: Path, folder: Path) -> None:
    """Start ``ptp`` from the dense arm's last RL checkpoint, ``ptp+r`` from the ``ptp`` arm's RL stage."""
    if recipe == "ptp" and (dense / "rl" / "final").is_dir():
        checkpoint = last_checkpoint(dense / "rl")
        if checkpoint is not None and (checkpoint / ROLLOUTS).is_file():
            shutil.copytree(checkpoint, folder / "rl" / checkpoint.name)
    if recipe == "ptp+r" and (ptp / "rl" / "final").is_dir():
        shutil.copytree(ptp / "rl", folder / "rl")


def run_arm(recipe: str, ratio: float, seed: int, args) -> Path:
    tag = "" if args.model == "embedded:smollm2-135m-instruct" else args.model.replace("/", "_") + "-"
    out = RESULTS_DIR / f"{name(recipe, ratio, seed, tag)}.json"
    if out.is_file():
        print(f"{out.name}: done")
        return out
    folder = args.work / name(recipe, ratio, seed, tag)
    config = resolve(
        "cpu-study",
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
        if recipe in SHARED_SFT[1:] and (dense / "sft" / "final").is_dir() and not (folder / "sft").exists():
            shutil.copytree(dense / "sft", folder / "sft")
        if not (folder / "rl").exists():
            _share_rl(recipe, dense, args.work / name("ptp", ratio, seed, tag), folder)
        run(config)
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
    RESULTS_DIR.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(summary, indent=1, default=str))
    return out


def report(paths: list[Path], figure: Path) -> str:
    rows: dict[tuple[str, float], list[dict]] = {}
    for path in paths:
        result = json.loads(path.read_text())
        rows.setdefault((result["recipe"], result["target"]), []).append(result)
    lines = [
        "| arm | target | seeds | parameters (M) | AvgImprove % (mean ± sd) | E_c | E_v | E_r | E_s | parse % | tokens |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    order = {r: i for i, r in enumerate(("dense", *RECIPES))}
    for (recipe, target), group in sorted(
        rows.items(), key=lambda item: (item[0][1], order.get(item[0][0], 99))
    ):
        scores = np.array([g["eval"]["avg_improve"] for g in group])
        errors = [  # over the runs in which some answer parsed; none is '-'
            [g["eval"]["per_behavior"][b]["error"] for g in group]
            for b in ("centerline", "refvel", "reverse", "smooth")
        ]
        errors = [np.mean([e for e in values if not np.isnan(e)] or [np.nan]) for values in errors]
        spread = f"{scores.std(ddof=1):.1f}" if len(scores) > 1 else "-"
        lines.append(
            f"| {recipe} | {target:g} | {len(group)} | {np.mean([g['params'] for g in group]) / 1e6:.1f} | "
            f"{scores.mean():.1f} ± {spread} | "
            + " | ".join("-" if np.isnan(e) else f"{e:.3f}" for e in errors)
            + f" | {100 * np.mean([g['eval']['parse_rate'] for g in group]):.0f} | "
            f"{np.mean([g['eval']['tokens_per_answer'] for g in group]):.0f} |"
        )
    pareto(paths, figure, title="Schedule study: SmolLM2-135M, MPC module (cpu-study)")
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
    parser.add_argument("--model", default="embedded:smollm2-135m-instruct")
    parser.add_argument("--work", type=Path, default=Path("runs/study"))
    parser.add_argument("--figure", type=Path, default=Path("docs/study_pareto.png"))
    args = parser.parse_args()
    if args.action == "report":
        print(report(sorted(RESULTS_DIR.glob("*.json")), args.figure))
        return
    chosen = arms(args.ratios)
    if args.arms:
        chosen = [parse_arm(arm, parser) for arm in args.arms]
    for seed in args.seeds:
        for recipe, ratio in chosen:
            print(run_arm(recipe, ratio, seed, args))


if __name__ == "__main__":
    main()
