"""The study's settings: its constants, arms and the :class:`Study` every arm of one study shares."""

from __future__ import annotations

import argparse
import shutil
from dataclasses import dataclass, field
from pathlib import Path

from bpf_train.config import RECIPES, RunConfig, resolve
from bpf_train.models import EMBEDDED

SCRIPT = "python benchmarks/study.py"
"""The command line the study prints in its commands."""
RESULTS_DIR = Path("benchmarks/results/study")
"""Where the results JSONs go by default (relative to the repository root, where the commands run)."""
MODULES = ("mpc", "decision")
PRUNED = RECIPES[1:]
"""The pruned arms, in the report's order."""
BEHAVIORS = ("centerline", "refvel", "reverse", "smooth")
ERRORS = ("E_c", "E_v", "E_r", "E_s")
SHARED_SFT = ("ptp", "ptp+r", "bpf-rl")
"""Arms whose SFT stage does not prune: they copy the dense arm's."""
SHARED = "shared.json"
"""What a run folder took from other arms' (stage -> source run, steps, seconds)."""
CASCADE_RECIPE = "bpf-sft-rl"
CASCADE_PAIRS = ((0.0, 0.0), (0.1, 0.1), (0.3, 0.1), (0.1, 0.3), (0.3, 0.3), (0.45, 0.1))
"""(decision ratio, MPC ratio) of the paper's cascade (Figs. 5-6); 0 is the dense arm."""
RATIOS = (0.2, 0.45)
"""The ratios of the MPC and decision parts; the MPC module then at :data:`LATER_RATIOS`."""
LATER_RATIOS = (0.1, 0.3)
DEPLOY_RATIOS = sorted((*RATIOS, *LATER_RATIOS))
"""The ratios of the deployment table (with the dense arm)."""
DECISION_CASES = 200
MLP_ALIGN = 32
QUANT = "Q5_K_M"
CHECKPOINTS = shutil.ignore_patterns("checkpoint-*")
KEPT_MODELS = {"dense": ("sft", "rl"), "ptp": ("rl",), CASCADE_RECIPE: ("rl",)}
"""The stage models a finished arm keeps, as later parts read them: the dense arm's SFT (ptp, ptp+r and bpf-rl
copy it) and RL (ptp, the cascade, the deployment table), ptp's (ptp+r copies it; freed once it has),
bpf-sft-rl's (the cascade, the deployment table). Every other model goes once its results are written."""
REBUILT = ("dense", CASCADE_RECIPE)
"""Arms ``run --rebuild`` trains again when their models are gone: the ones the cascade and deployment read."""


@dataclass
class Study:
    """The settings every arm of one study shares, and where its runs and results go."""

    preset: str = "cpu-study"
    model: str = EMBEDDED
    work: Path = Path("runs/study")
    results: Path = RESULTS_DIR
    decision_cases: int = DECISION_CASES
    mlp_align: int = MLP_ALIGN
    overrides: dict = field(default_factory=dict)
    keep_all: bool = False
    decision_work: Path | None = None
    """Where the decision arms' run folders are, if not in ``work`` (a study of MPC variants reads another
    study's decision models in its cascade)."""

    @property
    def tag(self) -> str:
        return "" if self.model == EMBEDDED else short(self.model) + "-"

    def name(self, module: str, recipe: str, ratio: float, seed: int) -> str:
        return f"{self.tag}{module}-{recipe}-{0 if recipe == 'dense' else ratio:g}-s{seed}"

    def folder(self, module: str, recipe: str, ratio: float, seed: int) -> Path:
        root = self.decision_work if module == "decision" and self.decision_work else self.work
        return root / self.name(module, recipe, ratio, seed)

    def result(self, module: str, recipe: str, ratio: float, seed: int) -> Path:
        return self.results / f"{self.name(module, recipe, ratio, seed)}.json"

    def config(self, module: str, recipe: str, ratio: float, seed: int) -> RunConfig:
        overrides = {
            "module": module,
            "recipe": recipe,
            "target": 0.0 if recipe == "dense" else ratio,
            "seed": seed,
            "model": self.model,
            "run_dir": str(self.folder(module, recipe, ratio, seed)),
            "eval_decision_cases": self.decision_cases,
            "prune_mlp_align": self.mlp_align,
            **self.overrides,
        }
        return resolve(self.preset, overrides=overrides)

    def flags(self) -> str:
        """The command-line flags that give this study (those that differ from the defaults)."""
        default, parts = Study(), []
        for option, value in (
            ("--preset", self.preset),
            ("--model", self.model),
            ("--work", self.work),
            ("--results", self.results),
            ("--decision-cases", self.decision_cases),
            ("--mlp-align", self.mlp_align),
            ("--decision-work", self.decision_work),
        ):
            if value != getattr(default, option[2:].replace("-", "_")):
                parts.append(f"{option} {value}")
        parts += [f"--set {key}={value}" for key, value in self.overrides.items()]
        return "".join(" " + part for part in parts)


def parse_arm(arm: str, parser: argparse.ArgumentParser) -> tuple[str, float]:
    """``"bpf-rl@0.2"`` -> ``("bpf-rl", 0.2)``; ``"dense"`` -> ``("dense", 0.0)``."""
    if arm == "dense":
        return ("dense", 0.0)
    recipe, _, ratio = arm.partition("@")
    try:
        target = float(ratio)
    except ValueError:
        target = None
    if recipe not in PRUNED or target is None or not 0 < target < 1:
        parser.error(
            f"arm {arm!r}: expected recipe@ratio with recipe in {', '.join(PRUNED)} and 0 < ratio < 1"
        )
    return (recipe, target)


def arms(ratios, with_dense: bool = True, recipes_=PRUNED) -> list[tuple[str, float]]:
    """Arms in the order they must run (the ones a later arm shares come first)."""
    return [("dense", 0.0)] * with_dense + [(recipe, ratio) for ratio in ratios for recipe in recipes_]


def arm_label(recipe: str, ratio: float) -> str:
    return "dense" if recipe == "dense" else f"{recipe}@{ratio:g}"


def cascade_recipe(ratio: float) -> str:
    """The arm the cascade and the deployment table read at ``ratio``: dense at 0, else BPF-SFT/RL."""
    return "dense" if ratio == 0 else CASCADE_RECIPE


def short(model: str) -> str:
    """A model's name without its hub owner or cache prefix."""
    return model.split(":")[-1].split("/")[-1]
