"""The schedule study: every arm of the paper on both modules, the cascade and the deployment table.

    python benchmarks/study.py plan                        # what is not run yet, with the commands, in order
    python benchmarks/study.py run --module mpc            # dense + every arm at 20% and 45%, seeds 0-2
    python benchmarks/study.py run --module decision --seeds 1 --arms dense bpf-rl@0.2   # some arms, in order
    python benchmarks/study.py cascade                     # trained decision -> MPC modules, the paper's pairs
    python benchmarks/study.py deploy                      # llama.cpp Q5_K_M table of the trained models
    python benchmarks/study.py report                      # every table and figure, from --results

Everything resumes where it stopped: a finished arm, pair or table is kept (its results JSON exists) and
skipped; an interrupted arm resumes from its newest checkpoint (``bpf-train``'s resume).

**Arms.** ``dense`` and, at each target ratio, ``ptp``, ``ptp+r``, ``sft-stage``, ``bpf-rl`` and ``bpf-sft-rl``
(see :mod:`bpf_train.recipes`), for ``--module mpc`` or ``decision``, with the same seeds and step budgets: the
``--preset`` (default ``cpu-study``) plus the study's own settings, the same for every arm: 200 decision
evaluation cases (``--decision-cases``; one case is half a point of accuracy), kept MLP widths a multiple of 32
(``--mlp-align``; see "Deployment" below) and any ``--set KEY=VALUE`` (a :class:`bpf_train.config.RunConfig`
key). The MPC module is scored by AvgImprove on the evaluation commands, the decision module by its accuracy
on the held-out cases, its format rate, tokens per answer and how often it answers "adhering" (a constant
verdict scores the share of its label).

**Sharing identical computation.** Arms that would compute the same steps share them; a shared stage's clock
comes with its log, so an arm's ``seconds`` are what it costs on its own, and ``own_seconds`` what this study
spent on it (``seconds`` less ``shared[stage]["seconds"]``). Before an arm shares, its settings are checked to
equal the source's in everything but the recipe and the target; otherwise it trains on its own.

- ``ptp``, ``ptp+r`` and ``bpf-rl`` do not prune during SFT: they copy the dense arm's finished SFT stage.
- ``ptp`` resumes from the dense arm's last RL checkpoint (saved at its last step, with the rollouts the
  post-training prune scores with), so its RL stage only prunes; ``ptp+r`` copies the ``ptp`` arm's RL stage
  and adds the recovery.
- ``sft-stage`` and ``bpf-sft-rl`` train their own SFT (they prune during it). Sharing the dense arm's steps
  before their SFT event would save ~5 SFT steps per arm but keep a full checkpoint (weights and AdamW
  moments, 1.6 GB for SmolLM2) per module and seed for the ratios still to come: ~10 GB over the study,
  on a disk that has already filled up here.

**Results** (``--results``, default ``benchmarks/results/study/``; committed), each with the command, versions and
seconds of each stage:

- ``<module>-<recipe>-<ratio>-s<seed>.json``: one arm (config, seed, sizes, pruning events, evaluation without
  the per-episode answers, which stay in the run folder's ``results.json``). The first study's files
  (``benchmarks/results/study-v1/<recipe>-<ratio>-s<seed>.json``, no ``kind``; an older recipe) are read as MPC arms
  under a "study v1" label: ``report --results benchmarks/results/study-v1 --figures docs/figures/study-v1``.
- ``cascade-d<decision ratio>-m<MPC ratio>-s<seed>.json``: one pair of the cascade (paper Figs. 5-6): the
  trained decision and MPC runs (``dense`` at 0, ``bpf-sft-rl`` otherwise) of that seed; end-to-end AvgImprove
  through the cascade (:func:`bpf_train.evaluate.evaluate_mpc` with its ``decision_model``) and end-to-end
  latency on llama.cpp (both models exported to Q5_K_M; per case the prompt and generated tokens and seconds
  of each stage, one case per evaluation command). Every pair of a seed is timed in one run, side by side
  (:func:`bpf_train.deploy.run_cascades`: case by case, each pair in turn), because two runs of one model on
  a shared machine differ by 10-20%; ``timed_with`` lists the pairs of that run, and when a pair lands the
  seed's pairs whose models the work folder holds are timed again together (older files timed each pair
  alone; ``report`` says which).
- ``deploy-<module>-s<seed>.json``: the paper's Table 1 for the trained models: dense and ``bpf-sft-rl`` at
  every ratio, exported to Q5_K_M once per ``--align-mlp`` (0: as pruned; 256: zero-padded for k-quants),
  benchmarked side by side like ``benchmarks/bench_deploy.py`` (size, memory, prefill and decode tok/s).

Run folders (checkpoints, models, the exported GGUF files under ``<work>/gguf``) live in ``--work`` (not
committed). Once an arm's results are written it keeps, unless ``--keep-all``, only what a later part reads
(its logs, config and ``results.json`` with every answer stay): the dense arm its SFT and RL models and its last
RL checkpoint without the optimizer state (``ptp`` takes no step after it), ``ptp`` its model until ``ptp+r``
has copied it, ``bpf-sft-rl`` its model (the cascade and the deployment table use dense and ``bpf-sft-rl``);
every other checkpoint and model is deleted. With SmolLM2 (a model is ~0.5 GB, a checkpoint 1.6 GB) that is
~1.6 GB per module and seed for the dense arm, ~0.45 GB per ``bpf-sft-rl`` model, and ~4 GB while an arm
trains: about 20 GB at the end of the whole study, and ~2.5 GB of GGUF files; ``plan`` shows what ``--work``
holds and the free disk.
Give each preset its own ``--work`` and ``--results``, and so each variant of one module's recipe (e.g.
``--set decision_context=true``: the MPC module trained with the decision text the cascade gives it);
``--decision-work runs/study`` lets such a variant's cascade read the first study's decision models. Where
``--work`` did not survive (another machine) but the results are committed, ``run`` finds those arms done;
``run --rebuild`` trains the dense and ``bpf-sft-rl`` arms the cascade and the deployment table read again into
their folders, keeping the committed results file and printing both scores (the cascade records the rebuilt
run's own scores as its ``alone``); ``plan``, ``cascade`` and ``deploy`` print those commands where a model is
missing, and ``run`` stops with them before an arm that shares the dense arm's steps would train them again.

**Deployment and** ``--mlp-align``. llama.cpp's k-quants need rows that are multiples of 256, and SmolLM2's
hidden size (576) is not one, so attention and gate/up are stored as Q5_1 whatever is pruned; only ffn_down's
rows (the MLP width) can be k-quants, and Q5_1 needs multiples of 32. Pruning with ``mlp_align=256`` (the README's
advice for a single prune) collapses SmolLM2's uniform schedules onto steps of 12.5% of the prunable
parameters (measured: targets 0.1/0.2/0.3/0.45 end at 0.125/0.25/0.25/0.458, and BPF-SFT/RL at 10% prunes
nothing during SFT); ``mlp_align=32`` ends within 0.7 points of every event's ratio, and every width stays
quantizable without padding. ``deploy`` measures both exports of each trained model.

**The report.** Per module and ratio: every arm's score (AvgImprove % or accuracy %) mean ± sd over seeds, the
four errors (MPC, mean ± sd over the runs in which some answer parsed) or the format rate (decision), parse
rate and tokens, the parameters removed per point lost against the dense arm (the paper's efficiency
measure; for a smaller dense model in the results, against the largest: the pick-a-smaller-model baseline),
and the paired per-seed differences ``bpf-sft-rl - ptp+r`` and ``bpf-rl - ptp+r`` with their mean ± sd. The
sentence on the paper's ordering (``bpf-sft-rl >= bpf-rl > ptp+r >= ptp``, ``sft-stage`` lowest) is decided on
paired differences ``d`` of the seeds both arms have, by this rule: ``A > B`` holds when ``mean(d) > sd(d)``
(the gain exceeds its own seed-to-seed spread; with 3 seeds that is a t statistic above 1.7), ``A >= B`` when
``mean(d) >= -sd(d)`` (A is not clearly below B), "sft-stage lowest" when every other pruned arm is ``>=`` it;
the ordering holds when every link holds, and is undecided with fewer than 2 paired seeds or a missing arm.
Then the cascade table and its Pareto figure, the deployment table, and the measured time of every part.

**How long each part takes on 2 cores.** With ``S``, ``R``, ``V``, ``E`` the seconds of an SFT stage, an RL
stage, a ``ptp+r`` recovery and an evaluation, and ``P`` a post-training prune, one seed of one module at ``n``
ratios costs::

    T = (S + R + E)  +  n * (5 E + 3 R + V + P + 2 S)
        dense           ptp (P+E), ptp+r (V+E), bpf-rl (R+E), sft-stage and bpf-sft-rl (S + R + E each)

so the MPC or decision part (n = 2, 3 seeds) is ``3 T``; 10% and 30% add ``3 n (...)`` without the dense
arm. A cascade pair costs its cascade evaluation (``E`` plus the decision stage's generation), the llama.cpp
latency of 20 cases (again for every pair of its seed, side by side) and, once per model, a GGUF export;
the deployment table one export and ~20 s of benchmark per model and ``--align-mlp`` value. ``report``
prints the measured terms (mean ``own_seconds`` per module, recipe and stage) and every part's hours, and
``plan`` the hours of what is left, from the same measurements.

On 2 cores, two ``run`` processes side by side with one thread each (``OMP_NUM_THREADS=1``; different seeds,
or arms of one seed that do not read each other, e.g. ``sft-stage`` beside ``bpf-sft-rl``, or either beside the
dense arm's chain) finish about twice the arms per hour of one process on both threads: measured, an MPC SFT
stage took 702-845 s that way, against 794-1371 s alone on two threads. ``seconds`` then count the shared
cores, as they do whenever anything else runs.

With the Qwen2.5 family on a machine that has it (a GPU and the hub or its cache), the paper's study is::

    python benchmarks/study.py run --module mpc --preset paper --work runs/study-paper \
        --results benchmarks/results/study-paper --model Qwen/Qwen2.5-3B-Instruct --mlp-align 256
    python benchmarks/study.py run --module mpc --preset paper --work runs/study-paper \
        --results benchmarks/results/study-paper --model Qwen/Qwen2.5-1.5B-Instruct --mlp-align 256 --arms dense
    python benchmarks/study.py report --results benchmarks/results/study-paper --figures docs/figures/study-paper

(Qwen2.5-3B's hidden size, 2048, is a multiple of 256: there every tensor can be a k-quant.) The smaller dense
model is the pick-a-smaller-model baseline of the removed-parameters-per-lost-point figure.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import shutil
import sys
import time
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from bpf_train import recipes
from bpf_train.config import PRESETS, RECIPES, RunConfig, resolve
from bpf_train.models import EMBEDDED
from bpf_train.plots import cascade_pareto, pareto, removed_per_lost_point
from bpf_train.rewards import ROLLOUTS
from bpf_train.run import LOCAL_KEYS, RESULTS, _versions, prepare_folder, run
from bpf_train.stages import FINAL, last_checkpoint, stage_seconds
from racellm_env.parsing import check_format, parse_params

SCRIPT = "python benchmarks/study.py"
RESULTS_DIR = Path(__file__).parent / "results" / "study"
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
"""The ratios of the MPC and decision parts; the MPC module then at :data:`LATER_RATIOS`, as time allows."""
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


# --------------------------------------------------------------------------------------------- settings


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
        return "" if self.model == EMBEDDED else _short(self.model) + "-"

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


# ------------------------------------------------------------------------------------------ the arms


def _copy(source: Path, target: Path, into: str | None = None, ignore=None) -> None:
    """Copy the folder ``source`` to ``target`` (or to ``target/into``); ``target`` appears complete or not at
    all, so a copy cut off is redone rather than taken for a stage or checkpoint."""
    partial = target.with_name(target.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    shutil.copytree(source, partial / into if into else partial, ignore=ignore)
    partial.rename(target)


def _same_training(source: Path, config: RunConfig) -> bool:
    """Whether the run in ``source`` has ``config``'s settings in everything but the recipe and target."""
    saved = source / "config.yaml"
    if not saved.is_file():
        return False
    old, new = RunConfig.load(saved).to_dict(), config.to_dict()
    differ = [k for k in new if k not in (*LOCAL_KEYS, "recipe", "target") and old.get(k) != new[k]]
    if differ:
        print(
            f"{config.folder.name}: not sharing {source.name}'s steps: settings differ in {', '.join(differ)}"
        )
    return not differ


def _checkpoint_seconds(checkpoint: Path) -> float:
    """Training seconds up to a checkpoint, from its trainer state's log."""
    state = json.loads((checkpoint / "trainer_state.json").read_text())
    return stage_seconds(state["log_history"]) or 0.0


def _stage_log_seconds(stage: Path) -> float:
    return stage_seconds(json.loads((stage / "log.json").read_text())) or 0.0


def share(study: Study, config: RunConfig) -> dict:
    """Copy into a new arm's folder the steps it shares with arms already trained (see the module docstring);
    returns and records (``shared.json``) what it took: stage -> source run, steps and seconds."""
    folder, module, recipe, seed = config.folder, config.module, config.recipe, config.seed
    record = folder / SHARED
    shared = json.loads(record.read_text()) if record.is_file() else {}
    dense = study.folder(module, "dense", 0.0, seed)
    sft_done = (dense / "sft" / FINAL).is_dir()
    if not (folder / "sft").exists() and recipe in SHARED_SFT and sft_done and _same_training(dense, config):
        _copy(dense / "sft", folder / "sft", ignore=CHECKPOINTS)
        shared["sft"] = {"from": dense.name, "steps": config.sft_steps,
                         "seconds": _stage_log_seconds(dense / "sft")}  # fmt: skip
    if not (folder / "rl").exists():
        if recipe == "ptp" and (dense / "rl" / FINAL).is_dir() and _same_training(dense, config):
            checkpoint = last_checkpoint(dense / "rl")
            if checkpoint is not None and (checkpoint / ROLLOUTS).is_file():
                _copy(checkpoint, folder / "rl", into=checkpoint.name)
                shared["rl"] = {"from": dense.name, "steps": int(checkpoint.name.split("-")[1]),
                                "seconds": _checkpoint_seconds(checkpoint)}  # fmt: skip
        ptp = study.folder(module, "ptp", config.target, seed)
        if recipe == "ptp+r" and (ptp / "rl" / FINAL).is_dir() and _same_training(ptp, config):
            _copy(ptp / "rl", folder / "rl", ignore=CHECKPOINTS)
            shared["rl"] = {"from": ptp.name, "steps": config.rl_steps,
                            "seconds": _stage_log_seconds(ptp / "rl")}  # fmt: skip
    record.write_text(json.dumps(shared, indent=1))
    return shared


def free(study: Study, config: RunConfig) -> None:
    """Delete from a finished arm's folder what no later part reads (see :data:`KEPT_MODELS`): its checkpoints
    (the dense arm keeps its last RL checkpoint, which ptp resumes from, without the optimizer state when ptp
    takes no step after it) and its stage models but the kept ones; ptp+r frees the ptp model it copied."""
    folder = config.folder
    keep = last_checkpoint(folder / "rl") if config.recipe == "dense" else None
    for checkpoint in folder.glob("*/checkpoint-*"):
        if checkpoint != keep:
            shutil.rmtree(checkpoint)
    if keep is not None and keep.name == f"checkpoint-{config.rl_steps}":
        (keep / "optimizer.pt").unlink(missing_ok=True)
    for stage in recipes.stages(config):
        if stage not in KEPT_MODELS.get(config.recipe, ()):
            shutil.rmtree(folder / stage / FINAL, ignore_errors=True)
    if config.recipe == "ptp+r" and (folder / SHARED).is_file():
        source = json.loads((folder / SHARED).read_text()).get("rl", {}).get("from")
        if source:
            shutil.rmtree(study.work / source / "rl" / FINAL, ignore_errors=True)


def _without_lists(mapping: dict) -> dict:
    return {k: v for k, v in mapping.items() if not isinstance(v, list)}


def holds_models(folder: Path, recipe: str) -> bool:
    """Whether an arm's run folder is finished and still holds the models later parts read (:data:`KEPT_MODELS`;
    a folder from another machine, or deleted, does not)."""
    return (folder / RESULTS).is_file() and all(
        (folder / stage / FINAL).is_dir() for stage in KEPT_MODELS.get(recipe, ())
    )


def run_arm(study: Study, module: str, recipe: str, ratio: float, seed: int, rebuild: bool = False) -> Path:
    """Train, evaluate and summarise one arm (or resume it, or find it done); returns its results file.

    ``rebuild``: an arm whose results file exists but whose run folder lacks the models later parts read (the
    dense and ``bpf-sft-rl`` arms: the cascade, the deployment table, the arms that copy the dense arm's steps)
    is trained again into its folder; its results file is kept and the new run's scores, printed beside the
    committed ones, stay in the folder's ``results.json`` (the cascade reads them from there)."""
    out = study.result(module, recipe, ratio, seed)
    config = study.config(module, recipe, ratio, seed)
    folder = config.folder
    again = rebuild and out.is_file() and recipe in REBUILT and not holds_models(folder, recipe)
    if out.is_file() and not again:
        print(f"{out.name}: done")
        return out
    lost = lost_models(study, [(module, "dense", 0.0, seed)] if recipe in SHARED_SFT else [])
    if lost and not (folder / "rl").exists():  # it would train the steps it shares again, on its own clock
        raise SystemExit(f"{folder.name} shares the dense arm's steps, but {study.work} no longer holds its "
                         "models; train them again first: " + "; ".join(rebuild_commands(study, lost)))  # fmt: skip
    if not (folder / RESULTS).is_file() or again:
        if (folder / RESULTS).is_file():  # finished, its models deleted: its answers are kept beside it
            (folder / RESULTS).rename(folder / "results-before-rebuild.json")
        prepare_folder(config)
        share(study, config)
        run(config)
    if not study.keep_all:
        free(study, config)
    results = json.loads((folder / RESULTS).read_text())
    if again:
        committed = json.loads(out.read_text())
        print(f"{folder.name}: models trained again; scores {score(results):.1f} now, "
              f"{score(committed):.1f} in {out.name} (kept)")  # fmt: skip
        return out
    shared = json.loads((folder / SHARED).read_text()) if (folder / SHARED).is_file() else {}
    keys = ("module", "recipe", "target", "seed", "model", "params", "params_dense", "pruning", "seconds",
            "versions", "config", "command")  # fmt: skip
    summary = {"kind": "arm", **{key: results[key] for key in keys}}
    summary["eval"] = _without_lists(results["eval"])
    summary["shared"] = shared
    summary["own_seconds"] = {
        stage: max(0.0, seconds - shared.get(stage, {}).get("seconds", 0.0))
        for stage, seconds in results["seconds"].items()
    }
    _write(out, summary)
    return out


def _write(path: Path, content: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial")
    partial.write_text(json.dumps(content, indent=1, default=str))
    partial.rename(path)


# ------------------------------------------------------------------------------ cascade and deployment


def _cascade_recipe(ratio: float) -> str:
    return "dense" if ratio == 0 else CASCADE_RECIPE


def pair_label(decision: float, mpc: float) -> str:
    return f"{decision:.0%}/{mpc:.0%}"


def cascade_result(study: Study, decision: float, mpc: float, seed: int) -> Path:
    return study.results / f"{study.tag}cascade-d{decision:g}-m{mpc:g}-s{seed}.json"


def gguf(study: Study, run_dir: Path, align_mlp: int, threads: int) -> Path:
    """The run's final model exported to Q5_K_M (kept in ``<work>/gguf``; written once)."""
    from bpf_train.cli import final_model
    from bpf_train.deploy import ExportConfig, export_once

    output = study.work / "gguf" / f"{run_dir.name}-{QUANT}-align{align_mlp}.gguf"
    model = str(final_model(run_dir))
    return export_once(
        ExportConfig(model=model, output=str(output), quant=QUANT, align_mlp=align_mlp, threads=threads)
    )


def lost_models(study: Study, wanted: list[tuple[str, str, float, int]]) -> list[tuple[str, str, float, int]]:
    """The arms of ``wanted`` (module, recipe, ratio, seed) whose results file exists but whose run folder no
    longer holds their models (``run --rebuild`` trains them again)."""
    return [
        a
        for a in dict.fromkeys(wanted)
        if study.result(*a).is_file() and not holds_models(study.folder(*a), a[1])
    ]


def rebuild_commands(study: Study, lost: list[tuple[str, str, float, int]]) -> list[str]:
    """The ``run --rebuild`` commands that train the ``lost`` arms' models again, one per module and seed."""
    labels: dict[tuple[str, int], list[str]] = {}
    for module, recipe, ratio, seed in lost:
        labels.setdefault((module, seed), []).append(arm_label(recipe, ratio))
    return [
        f"{SCRIPT} run --module {m} --seeds {s} --arms {' '.join(names)} --rebuild{study.flags()}"
        for (m, s), names in labels.items()
    ]


def ready(study: Study, part: str, wanted: list[tuple[str, str, float, int]]) -> bool:
    """Whether every arm of ``wanted`` has a run folder that holds its models; if not, prints what to run first."""
    lost = lost_models(study, wanted)
    unfinished = [
        a for a in dict.fromkeys(wanted) if a not in lost and not holds_models(study.folder(*a), a[1])
    ]
    if unfinished:
        names = ", ".join(f"{m} {arm_label(r, x)}" for m, r, x, _ in unfinished)
        print(f"{part}: needs the finished {names} arm(s)")
    if lost:
        names = ", ".join(f"{m} {arm_label(r, x)}" for m, r, x, _ in lost)
        print(f"{part}: {study.work} no longer holds the models of {names}; train them again with: "
              + "; ".join(rebuild_commands(study, lost)))  # fmt: skip
    return not (unfinished or lost)


def run_pair(study: Study, decision: float, mpc: float, seed: int, args) -> Path | None:
    """One cascade pair's end-to-end AvgImprove (transformers, greedy) and both GGUF exports; its latency is
    left to :func:`time_pairs`. None if a run it needs is not finished."""
    from transformers import AutoTokenizer

    from bpf_train.cli import final_model
    from bpf_train.evaluate import evaluate_mpc
    from bpf_train.stages import load_model

    out = cascade_result(study, decision, mpc, seed)
    if out.is_file():
        print(f"{out.name}: done")
        return out
    runs = pair_runs(study, decision, mpc, seed)
    if not ready(study, f"cascade {pair_label(decision, mpc)} seed {seed}", pair_arms(decision, mpc, seed)):
        return None
    configs = {m: RunConfig.load(folder / "config.yaml") for m, folder in runs.items()}
    trained = {m: json.loads((folder / RESULTS).read_text()) for m, folder in runs.items()}
    seconds, load = {}, [os.getloadavg()[0]]

    started = time.perf_counter()
    models = {m: load_model(final_model(folder), configs[m]) for m, folder in runs.items()}
    tokenizer = AutoTokenizer.from_pretrained(final_model(runs["mpc"]))
    evaluation = evaluate_mpc(models["mpc"], tokenizer, configs["mpc"], decision_model=models["decision"])
    seconds["eval"] = time.perf_counter() - started

    started = time.perf_counter()
    for folder in runs.values():
        gguf(study, folder, args.align_mlp, args.threads)
    seconds["export"] = time.perf_counter() - started
    load.append(os.getloadavg()[0])
    summary = {
        "kind": "cascade", "decision_target": decision, "mpc_target": mpc, "seed": seed, "model": study.model,
        "runs": {m: folder.name for m, folder in runs.items()},
        "params": {m: trained[m]["params"] for m in runs},
        "alone": {"mpc_avg_improve": trained["mpc"]["eval"]["avg_improve"],
                  "decision_accuracy": trained["decision"]["eval"]["accuracy"]},
        "eval": _without_lists(evaluation), "latency": None,
        "seconds": seconds, "load_average": load, "command": " ".join(sys.argv),
        "versions": _versions(),
    }  # fmt: skip
    _write(out, summary)
    return out


def pair_arms(decision: float, mpc: float, seed: int) -> list[tuple[str, str, float, int]]:
    """The arms (module, recipe, ratio, seed) a cascade pair reads: decision first."""
    return [(m, _cascade_recipe(r), r, seed) for m, r in (("decision", decision), ("mpc", mpc))]


def pair_runs(study: Study, decision: float, mpc: float, seed: int) -> dict[str, Path]:
    """The run folders a cascade pair reads, by module."""
    return {arm[0]: study.folder(*arm) for arm in pair_arms(decision, mpc, seed)}


def time_pairs(study: Study, seed: int, args) -> None:
    """Times, side by side in one llama.cpp run (:func:`bpf_train.deploy.run_cascades`), every cascade pair of
    ``seed`` whose results are in and whose run folders hold their models, and writes each pair's latency
    with the pairs it was timed with (``timed_with``); skipped where those pairs were timed together already.
    Pairs whose models are gone keep their latency."""
    from bpf_train.deploy import CascadeCase, LlamaCppRunner, run_cascades
    from bpf_train.evaluate import evaluation_prompts

    pairs = {}
    for path in sorted(study.results.glob(f"{study.tag}cascade-d*-m*-s{seed}.json")):
        content = json.loads(path.read_text())
        d, m = content["decision_target"], content["mpc_target"]
        if all(holds_models(study.folder(*arm), arm[1]) for arm in pair_arms(d, m, seed)):
            pairs[pair_label(d, m)] = (path, content, pair_runs(study, d, m, seed))
    labels = list(pairs)
    if not labels:
        print(f"seed {seed}: no finished cascade pair whose models {study.work} holds: nothing to time")
        return
    if all((c["latency"] or {}).get("timed_with") == labels for _, c, _ in pairs.values()):
        print(f"seed {seed}: latency of {', '.join(labels)} timed together: done")
        return
    print(f"seed {seed}: timing {', '.join(labels)} side by side on llama.cpp", flush=True)
    _, _, first_runs = pairs[labels[0]]
    configs = {m: RunConfig.load(folder / "config.yaml") for m, folder in first_runs.items()}
    prompts_ = evaluation_prompts(configs["mpc"])[:: configs["mpc"].eval_episodes][: args.latency_cases]
    cases = [CascadeCase(p.command, p.decision, p.with_decision) for p in prompts_]
    files = {label: [gguf(study, f, args.align_mlp, args.threads) for f in runs.values()]
             for label, (_, _, runs) in pairs.items()}  # fmt: skip
    load, started = [os.getloadavg()[0]], time.perf_counter()
    with ExitStack() as stack:
        runners = {f: stack.enter_context(LlamaCppRunner(f, n_ctx=args.n_ctx, threads=args.threads))
                   for f in dict.fromkeys(f for both in files.values() for f in both)}  # fmt: skip
        done = run_cascades(
            {label: (runners[d], runners[m]) for label, (d, m) in files.items()}, cases,
            decision_max_tokens=configs["decision"].completion_tokens,
            mpc_max_tokens=configs["mpc"].completion_tokens,
        )  # fmt: skip
    run_seconds = time.perf_counter() - started
    load.append(os.getloadavg()[0])
    for label, (path, content, _) in pairs.items():
        rows = []
        for result in done[label]:
            row = {"case": result.case, "seconds": result.seconds}
            for stage in ("decision", "mpc"):
                c = getattr(result, stage)
                row |= {f"{stage}_prompt_tokens": c.prompt_tokens, f"{stage}_tokens": c.generated_tokens,
                        f"{stage}_seconds": c.seconds, f"{stage}_text": c.text}  # fmt: skip
            rows.append(row)
        numbers = [key for key in rows[0] if key != "case" and not key.endswith("_text")]
        content["latency"] = {
            **{key: float(np.mean([row[key] for row in rows])) for key in numbers},
            "quant": QUANT, "align_mlp": args.align_mlp, "threads": args.threads, "timed_with": labels,
            "run_seconds": run_seconds, "load_average": load, "command": " ".join(sys.argv), "cases": rows,
        }  # fmt: skip
        content["seconds"]["latency"] = float(sum(row["seconds"] for row in rows))
        _write(path, content)
    print(f"seed {seed}: {len(labels)} pairs timed in {run_seconds:.0f} s", flush=True)


def deploy_result(study: Study, module: str, seed: int) -> Path:
    return study.results / f"{study.tag}deploy-{module}-s{seed}.json"


def run_deploy(study: Study, module: str, seed: int, args) -> Path | None:
    """The deployment table of one module's trained models (dense and ``bpf-sft-rl`` at every ratio)."""
    from bpf_train.deploy import bench_models

    out = deploy_result(study, module, seed)
    if out.is_file():
        print(f"{out.name}: done")
        return out
    arms_ = [(_cascade_recipe(r), r) for r in (0.0, *args.ratios)]
    runs = {(recipe, r): study.folder(module, recipe, r, seed) for recipe, r in arms_}
    if not ready(study, f"deploy {module} seed {seed}", [(module, *arm, seed) for arm in arms_]):
        return None
    load, started = [os.getloadavg()[0]], time.perf_counter()
    rows, files = [], []
    for (recipe, ratio), folder in runs.items():
        for align in args.align_mlp:
            files.append(gguf(study, folder, align, args.threads))
            trained = json.loads((folder / RESULTS).read_text())
            rows.append({"recipe": recipe, "target": ratio, "align_mlp": align, "run": folder.name,
                         "params": trained["params"]})  # fmt: skip
    export_seconds = time.perf_counter() - started
    started = time.perf_counter()
    measured = bench_models(
        files, n_prompt=args.n_prompt, n_gen=args.n_gen, repetitions=args.repetitions, threads=args.threads
    )
    for row, result in zip(rows, measured, strict=True):
        row.update(dataclasses.asdict(result))
    load.append(os.getloadavg()[0])
    summary = {
        "kind": "deploy", "module": module, "seed": seed, "model": study.model, "quant": QUANT,
        "settings": {"n_prompt": args.n_prompt, "n_gen": args.n_gen, "repetitions": args.repetitions,
                     "threads": args.threads},
        "rows": rows, "seconds": {"export": export_seconds, "bench": time.perf_counter() - started},
        "load_average": load, "command": " ".join(sys.argv), "versions": _versions(),
    }  # fmt: skip
    _write(out, summary)
    return out


# ------------------------------------------------------------------------------------------ the report


V1_NOTE = (
    "**Study v1** (results files without a 'kind', as in benchmarks/results/study-v1/): the first study, MPC module "
    "only, trained with the recipe before issue 13's prompts, teachers and presets (its `cpu-study` then: SFT 12 "
    "steps of 4 examples, compact prompts, teachers of budget 8, RL on training_ring at temperature 1, 20 "
    "evaluation episodes). Not comparable with a later "
    "study's results."
)
"""What the report says of results an earlier study.py wrote (arm files with no 'kind')."""


def load_results(folder: Path) -> dict[str, list[dict]]:
    """The results JSONs of ``folder`` by kind ('arm', 'cascade', 'deploy'); an arm file with no kind is from
    study v1 (:data:`V1_NOTE`, marked ``"v1": True``), an MPC arm."""
    found: dict[str, list[dict]] = {"arm": [], "cascade": [], "deploy": []}
    for path in sorted(Path(folder).glob("*.json")):
        result = json.loads(path.read_text())
        if "kind" not in result:
            result.update(kind="arm", v1=True, module=result.get("module", "mpc"))
        result["path"] = path
        found[result["kind"]].append(result)
    return found


def score(result: dict) -> float:
    """AvgImprove % (MPC) or accuracy % (decision)."""
    evaluation = result["eval"]
    return evaluation["avg_improve"] if result["module"] == "mpc" else 100 * evaluation["accuracy"]


def _mean_sd(values, digits: int = 1) -> str:
    values = [v for v in values if not (isinstance(v, float) and math.isnan(v))]
    if not values:
        return "-"
    spread = f"{np.std(values, ddof=1):.{digits}f}" if len(values) > 1 else "-"
    return f"{np.mean(values):.{digits}f} ± {spread}"


def _percent(shares) -> str:
    """The mean of the recorded shares in percent, or - when none was recorded."""
    shares = [s for s in shares if s is not None]
    return f"{100 * np.mean(shares):.0f}" if shares else "-"


def _sd(values) -> float:
    return float(np.std(values, ddof=1)) if len(values) > 1 else 0.0


def paired(a: list[dict], b: list[dict]) -> dict[int, float]:
    """Per seed both arms have: score(a) - score(b)."""
    first, second = {r["seed"]: score(r) for r in a}, {r["seed"]: score(r) for r in b}
    return {seed: first[seed] - second[seed] for seed in sorted(first.keys() & second.keys())}


def link(a: list[dict] | None, b: list[dict] | None, strict: bool) -> bool | None:
    """Whether ``A > B`` (strict) or ``A >= B`` holds on the paired differences; None when undecided."""
    if not a or not b:
        return None
    d = list(paired(a, b).values())
    if len(d) < 2:
        return None
    mean, sd = float(np.mean(d)), float(np.std(d, ddof=1))
    return mean > sd if strict else mean >= -sd


def ordering(group: dict[str, list[dict]]) -> str:
    """The sentence on the paper's ordering at one ratio (``group``: recipe -> results), by :func:`link`."""
    links = [("bpf-sft-rl", "bpf-rl", False), ("bpf-rl", "ptp+r", True), ("ptp+r", "ptp", False)]
    links += [(other, "sft-stage", False) for other in ("ptp", "ptp+r", "bpf-rl", "bpf-sft-rl")]
    missing = [r for r in PRUNED if r not in group]
    if missing:
        return f"cannot be decided yet: no {', '.join(missing)} result"
    verdicts = {(a, b): link(group[a], group[b], strict) for a, b, strict in links}
    if any(v is None for v in verdicts.values()):
        return "cannot be decided yet: fewer than 2 seeds paired for some arms"

    def text(a, b, strict):
        d = list(paired(group[a], group[b]).values())
        return f"{a} {'>' if strict else '>='} {b} ({np.mean(d):+.1f} ± {np.std(d, ddof=1):.1f})"

    failed = [text(a, b, strict) for a, b, strict in links if not verdicts[(a, b)]]
    if not failed:
        return "holds: " + ", ".join(text(a, b, s) for a, b, s in links[:3]) + ", and sft-stage is lowest"
    return "does not hold; failing: " + "; ".join(failed)


def module_report(module: str, results: list[dict], figures: Path) -> str:
    """Per model and ratio: the arms' table, the paired differences and the ordering sentence; the module's
    Pareto and removed-per-lost-point figures."""
    groups: dict[tuple[str, str, float], list[dict]] = {}
    for r in results:
        groups.setdefault((r["model"], r["recipe"], r["target"]), []).append(r)
    params = {arm: float(np.mean([r["params"] for r in group])) for arm, group in groups.items()}
    mean = {arm: float(np.mean([score(r) for r in group])) for arm, group in groups.items()}
    dense = {arm[0]: arm for arm in groups if arm[1] == "dense"}
    largest = max(dense, key=lambda model: params[dense[model]], default=None)

    def removed_per_point(arm) -> float | None:
        model, recipe, _ = arm
        reference = dense.get(largest if recipe == "dense" else model)
        if reference is None or reference == arm:
            return None
        lost = mean[reference] - mean[arm]  # under the table's 0.05 points: float noise of the same answers
        return (params[reference] - params[arm]) / 1e6 / lost if lost >= 0.05 else math.inf

    what = "AvgImprove %" if module == "mpc" else "accuracy %"
    columns = ["model", "arm", "target", "seeds", "parameters (M)", f"{what} (mean ± sd)"]
    columns += [
        "M removed per lost point",
        *((*ERRORS, "parse %") if module == "mpc" else ("format %",)),
        "tokens",
        *(() if module == "mpc" else ("answers 'adhering' %",)),
    ]

    def row(arm) -> str:
        group, efficiency = groups[arm], removed_per_point(arm)
        cells = [_short(arm[0]), arm[1], f"{arm[2]:g}", str(len(group)), f"{params[arm] / 1e6:.1f}"]
        cells.append(_mean_sd([score(r) for r in group]))
        cells.append(
            "-" if efficiency is None else "no loss" if math.isinf(efficiency) else f"{efficiency:.2f}"
        )
        if module == "mpc":
            cells += [_mean_sd([r["eval"]["per_behavior"][b]["error"] for r in group], 3) for b in BEHAVIORS]
            cells.append(_percent([r["eval"]["parse_rate"] for r in group]))
        else:
            cells.append(_percent([r["eval"]["format_rate"] for r in group]))
        cells.append(f"{np.mean([r['eval']['tokens_per_answer'] for r in group]):.0f}")
        if module == "decision":
            cells.append(_percent([r["eval"].get("answers_adhering") for r in group]))
        return "| " + " | ".join(cells) + " |"

    order = {recipe: i for i, recipe in enumerate(RECIPES)}
    lines = [f"## {'MPC' if module == 'mpc' else 'Decision'} module ({what})"]
    if module == "decision":
        cases = sorted({r["config"]["eval_decision_cases"] for r in results})
        lines.append(f"\nAccuracy on {' or '.join(map(str, cases))} held-out decision cases per run.")
        adhering = sorted({r["eval"]["labels_adhering"] for r in results if "labels_adhering" in r["eval"]})
        if len(adhering) == 1:
            lines[-1] += (
                f" {100 * adhering[0]:.1f}% of them adhere, so one verdict given to every case scores "
                f'{100 * adhering[0]:.1f}% ("adhering") or {100 - 100 * adhering[0]:.1f}% ("not adhering"); '
                'the last column says how often an arm answers "adhering" (- where its run did not record it).'
            )
    bars = []
    for model in sorted({arm[0] for arm in groups}, key=lambda m: -params.get(dense.get(m), 0)):
        mine = sorted((a for a in groups if a[0] == model), key=lambda a: (a[2], order[a[1]]))
        for target in sorted({a[2] for a in mine if a[1] != "dense"}) or [None]:
            shown = [a for a in mine if a[1] == "dense" or a[2] == target]
            title = _short(model) + (f", {target:.0%}" if target else "")
            lines += ["", f"### {title}", "", "| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
            lines += [row(arm) for arm in shown]
            if target is None:
                continue
            at = {a[1]: groups[a] for a in shown if a[1] != "dense"}
            lines.append("")
            for a in ("bpf-sft-rl", "bpf-rl"):
                if a in at and "ptp+r" in at:
                    d = paired(at[a], at["ptp+r"])
                    each = ", ".join(f"s{seed} {v:+.1f}" for seed, v in d.items())
                    lines.append(f"- paired {a} - ptp+r: {_mean_sd(list(d.values()))} points ({each})")
            lines.append(f"- at {target:.0%}, the paper's ordering (bpf-sft-rl >= bpf-rl > ptp+r >= ptp, "
                         f"sft-stage lowest) {ordering(at)}.")  # fmt: skip
        for arm in mine:
            efficiency = removed_per_point(arm)
            if efficiency is not None:
                label = f"{arm[1]}\n{arm[2]:.0%}"
                bars.append((f"{_short(model)}\n{label}" if len(dense) > 1 else label, arm[1], efficiency))
    figures.mkdir(parents=True, exist_ok=True)
    name = "AvgImprove" if module == "mpc" else "decision accuracy"
    pareto([r["path"] for r in results], figures / f"study_{module}_pareto.png",
           title=f"Schedule study: parameters vs {name} ({module} module)")  # fmt: skip
    if bars:
        removed_per_lost_point(bars, figures / f"study_{module}_efficiency.png")
    return "\n".join(lines)


def _short(model: str) -> str:
    return model.split(":")[-1].split("/")[-1]


def cascade_report(results: list[dict], figures: Path) -> str:
    groups: dict[tuple[float, float], list[dict]] = {}
    for r in results:
        groups.setdefault((r["decision_target"], r["mpc_target"]), []).append(r)
    lines = ["## The cascade (decision -> MPC, BPF-SFT/RL; latency on llama.cpp Q5_K_M)", "",
             "| pair (decision/MPC) | seeds | parameters decision + MPC (M) | end-to-end AvgImprove % | "
             "MPC alone % | decision accuracy % | decision tokens | MPC tokens | latency s | decision s | MPC s |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    points = {}
    for (d, m), group in sorted(groups.items()):
        timed = [r["latency"] for r in group if r["latency"]]
        scores = [r["eval"]["avg_improve"] for r in group]
        lines.append(
            f"| {pair_label(d, m)} | {len(group)} | {_pair_params(group[0]):.1f} | {_mean_sd(scores)} | "
            f"{_mean_sd([r['alone']['mpc_avg_improve'] for r in group])} | "
            f"{_mean_sd([100 * r['alone']['decision_accuracy'] for r in group])} | {_latency_cells(timed)} |"
        )
        points[pair_label(d, m)] = {"label": f"{pair_label(d, m)} n={len(group)}", "params": _pair_params(group[0]),
                                    "score": float(np.mean(scores)), "score_sd": _sd(scores)}  # fmt: skip
    runs: dict[tuple[int, tuple[str, ...]], list[dict]] = {}
    for r in results:
        if r["latency"]:
            label = pair_label(r["decision_target"], r["mpc_target"])
            runs.setdefault((r["seed"], tuple(r["latency"].get("timed_with", [label]))), []).append(r)
    together = {key: group for key, group in runs.items() if len(key[1]) > 1}
    alone = sorted((pair_label(r["decision_target"], r["mpc_target"]), seed)
                   for (seed, labels), group in runs.items() if len(labels) == 1 for r in group)  # fmt: skip
    latency_label = "end-to-end latency on llama.cpp (s)"
    if together:
        lines += ["", "Latency timed side by side (one llama.cpp run per seed, the pairs interleaved case by case, so "
                  "that a slow spell of the machine falls on every pair alike: these compare):"]  # fmt: skip
        for (seed, _), group in sorted(together.items()):
            lines += ["", f"Seed {seed}:", "",
                      "| pair (decision/MPC) | parameters (M) | end-to-end AvgImprove % | decision tokens | "
                      "MPC tokens | latency s | decision s | MPC s | decision format on llama.cpp % | "
                      "MPC answers parse on llama.cpp % |", "|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
            for r in sorted(group, key=lambda r: (r["decision_target"], r["mpc_target"])):
                lines.append(f"| {pair_label(r['decision_target'], r['mpc_target'])} | {_pair_params(r):.1f} | "
                             f"{r['eval']['avg_improve']:.1f} | {_latency_cells([r['latency']])} | "
                             f"{_deployed_format(r['latency'])} |")  # fmt: skip
        (seed, _), group = max(together.items(), key=lambda item: (len(item[0][1]), -item[0][0]))
        for r in group:
            points[pair_label(r["decision_target"], r["mpc_target"])]["latency"] = r["latency"]["seconds"]
        latency_label = f"end-to-end latency on llama.cpp (s), seed {seed}, one run"
    else:
        for (d, m), group in groups.items():
            timed = [r["latency"]["seconds"] for r in group if r["latency"]]
            if timed:
                points[pair_label(d, m)] |= {"latency": float(np.mean(timed)), "latency_sd": _sd(timed)}
    if alone:
        lines += ["", "Timed alone, one run each (these compare only within a run): "
                  + ", ".join(f"{label} seed {seed}" for label, seed in alone) + "."]  # fmt: skip
    cascade_pareto(list(points.values()), figures / "study_cascade.png", latency_label=latency_label)
    return "\n".join(lines)


def _pair_params(result: dict) -> float:
    return (result["params"]["decision"] + result["params"]["mpc"]) / 1e6


def _latency_cells(timed: list[dict]) -> str:
    """Tokens and seconds per stage of a pair's llama.cpp latency (means over ``timed``; '-' if untimed)."""
    if not timed:
        return " | ".join(["-"] * 5)
    tokens = [f"{np.mean([t[key] for t in timed]):.0f}" for key in ("decision_tokens", "mpc_tokens")]
    seconds = [f"{np.mean([t[key] for t in timed]):.2f}" for key in ("decision_seconds", "mpc_seconds")]
    return " | ".join([*tokens, _mean_sd([t["seconds"] for t in timed], 2), *seconds])


def _deployed_format(latency: dict) -> str:
    """How often the timed llama.cpp answers keep the format the evaluation scores (a decision answer's one
    reasoning and one answer block, an MPC parameter dict that parses): the end-to-end AvgImprove is measured
    on the trained models in transformers, the latency on their Q5_K_M exports, whose greedy answers can
    differ."""
    cases = latency["cases"]
    decision = np.mean([check_format(case["decision_text"]) is None for case in cases])
    mpc = np.mean([parse_params(case["mpc_text"]).found for case in cases])
    return f"{100 * decision:.0f} | {100 * mpc:.0f}"


def deploy_report(results: list[dict]) -> str:
    from bpf_train.deploy import BenchResult, format_bench_table

    lines = ["## Deployment of the trained models (llama.cpp Q5_K_M)"]
    names = [f.name for f in dataclasses.fields(BenchResult)]
    for r in sorted(results, key=lambda r: (r["module"], r["seed"])):
        s = r["settings"]
        lines += ["", f"### {r['module']} module, seed {r['seed']} ({s['threads']} thread(s), pp{s['n_prompt']} + "
                  f"tg{s['n_gen']}, median of {s['repetitions']}; load average {r['load_average'][0]:.1f} -> "
                  f"{r['load_average'][-1]:.1f})", ""]  # fmt: skip
        rows = []
        for row in r["rows"]:
            name = "dense" if row["recipe"] == "dense" else f"{row['recipe']} {row['target']:.0%}"
            label = f"{name} ({row['params'] / 1e6:.1f} M, align {row['align_mlp']})"
            rows.append(BenchResult(**{**{k: row[k] for k in names}, "name": label}))
        lines.append(format_bench_table(rows))
    return "\n".join(lines)


def _own_seconds(result: dict) -> dict[str, float]:
    return result["own_seconds"] if "own_seconds" in result else result["seconds"]


def time_report(found: dict[str, list[dict]]) -> str:
    """Measured own seconds per module, recipe and stage (mean over runs), and the hours of what ran."""
    lines = ["## Time on 2 cores (mean own seconds per arm; shared steps counted once)", "",
             "| module | arm | runs | SFT s | RL s | recovery s | eval s | total h |", "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    by_arm: dict[tuple[str, str], list[dict]] = {}
    for r in found["arm"]:
        by_arm.setdefault((r["module"], r["recipe"]), []).append(_own_seconds(r))
    for (module, recipe), runs in sorted(by_arm.items(), key=lambda x: (x[0][0], RECIPES.index(x[0][1]))):
        cells = [
            f"{np.mean([s.get(stage, 0.0) for s in runs]):.0f}" for stage in ("sft", "rl", "recovery", "eval")
        ]
        lines.append(f"| {module} | {recipe} | {len(runs)} | {' | '.join(cells)} | "
                     f"{np.mean([sum(s.values()) for s in runs]) / 3600:.2f} |")  # fmt: skip
    parts = [("arms", sum(sum(_own_seconds(r).values()) for r in found["arm"]))]
    parts.append(("cascade pairs", sum(sum(r["seconds"].values()) for r in found["cascade"])))
    parts.append(("deployment tables", sum(sum(r["seconds"].values()) for r in found["deploy"])))
    lines += ["", "So far: " + ", ".join(f"{name} {seconds / 3600:.1f} h" for name, seconds in parts) + "."]
    return "\n".join(lines)


def report(results_dir: Path, figures: Path) -> str:
    """Every table (markdown) and figure of the study from the results JSONs in ``results_dir``."""
    found = load_results(results_dir)
    sections = [V1_NOTE] if any(r.get("v1") for r in found["arm"]) else []
    for module in MODULES:
        results = [r for r in found["arm"] if r["module"] == module]
        if results:
            sections.append(module_report(module, results, figures))
    if found["cascade"]:
        sections.append(cascade_report(found["cascade"], figures))
    if found["deploy"]:
        sections.append(deploy_report(found["deploy"]))
    if found["arm"]:
        sections.append(time_report(found))
    return "\n\n".join(sections) or f"no results in {results_dir}"


# -------------------------------------------------------------------------------------------- the plan


def plan(study: Study, seeds: list[int]) -> str:
    """What is not run yet, part by part in the issue's order, with the exact commands that run it and its
    hours estimated from the arms already measured (mean own seconds of the same module and recipe)."""
    found = load_results(study.results)
    measured: dict[tuple[str, str], list[float]] = {}
    for r in found["arm"]:
        if r["model"] == study.model:
            measured.setdefault((r["module"], r["recipe"]), []).append(sum(_own_seconds(r).values()))
    flags = study.flags()
    lines, number = [], 0

    def arms_part(title: str, module: str, chosen: list[tuple[str, float]]) -> None:
        nonlocal number
        number += 1
        todo = {s: [a for a in chosen if not study.result(module, *a, s).is_file()] for s in seeds}
        count = sum(map(len, todo.values()))
        known = [
            np.mean(measured[(module, a[0])]) for s in seeds for a in todo[s] if (module, a[0]) in measured
        ]
        hours = (
            f"about {sum(known) / 3600:.1f} h for {len(known)} of them at the measured times"
            if known
            else "no arm of these kinds measured yet"
        )
        lines.append(f"{number}. {title}: {len(chosen) * len(seeds) - count} of {len(chosen) * len(seeds)} arms done"
                     + (f"; {count} to run ({hours})" if count else ""))  # fmt: skip
        # ptp, ptp+r and bpf-rl copy the dense arm's steps; without its models each would train them alone.
        rebuild_part([(module, "dense", 0.0, s) for s in seeds if any(r in SHARED_SFT for r, _ in todo[s])])
        for s in seeds:
            if todo[s]:
                names = " ".join(arm_label(*a) for a in todo[s])
                lines.append(f"   {SCRIPT} run --module {module} --seeds {s} --arms {names}{flags}")

    def rebuild_part(wanted: list[tuple[str, str, float, int]]) -> None:
        lost = lost_models(study, wanted)
        if lost:
            hours = sum(np.mean(measured[(m, r)]) for m, r, _, _ in lost) / 3600  # their results are measured
            lines.append(f"   first, {len(lost)} arm(s) whose results are in but whose models {study.work} no "
                         f"longer holds (about {hours:.1f} h):")  # fmt: skip
            lines.extend(f"   {command}" for command in rebuild_commands(study, lost))

    seeds_flag = " ".join(map(str, seeds))
    arms_part("MPC module at 20% and 45%, every arm", "mpc", arms(RATIOS))
    arms_part("decision module at 20% and 45%, every arm", "decision", arms(RATIOS))
    for module, index in (("mpc", 1), ("decision", 0)):
        ratios = sorted({pair[index] for pair in CASCADE_PAIRS} - {0.0, *RATIOS})
        arms_part(f"the cascade's other {module} models", module,
                  arms(ratios, with_dense=False, recipes_=(CASCADE_RECIPE,)))  # fmt: skip
    pairs = [
        (d, m, s) for d, m in CASCADE_PAIRS for s in seeds if not cascade_result(study, d, m, s).is_file()
    ]
    number += 1
    lines.append(f"{number}. the cascade: {len(CASCADE_PAIRS) * len(seeds) - len(pairs)} of "
                 f"{len(CASCADE_PAIRS) * len(seeds)} pairs done"
                 + (f"; {', '.join(sorted({pair_label(d, m) for d, m, _ in pairs}))} to run" if pairs else ""))  # fmt: skip
    if pairs:
        rebuild_part(
            [(m, _cascade_recipe(r), r, s) for d, mpc, s in pairs for m, r in (("mpc", mpc), ("decision", d))]
        )
        lines.append(f"   {SCRIPT} cascade --seeds {seeds_flag}{flags}")
    rest = [a for a in arms(LATER_RATIOS, with_dense=False) if a[0] != CASCADE_RECIPE]
    arms_part("MPC module at 10% and 30%, the other arms", "mpc", rest)
    number += 1
    left = [m for m in MODULES if not deploy_result(study, m, seeds[0]).is_file()]
    lines.append(f"{number}. deployment of the trained models (seed {seeds[0]}): "
                 + (f"{', '.join(left)} to run" if left else "done"))  # fmt: skip
    if left:
        rebuild_part([(m, _cascade_recipe(r), r, seeds[0]) for m in left for r in (0.0, *DEPLOY_RATIOS)])
        lines.append(f"   {SCRIPT} deploy --modules {' '.join(left)} --seed {seeds[0]}{flags}")
    held = sum(f.stat().st_size for f in study.work.rglob("*") if f.is_file()) if study.work.is_dir() else 0
    disk = next(p for p in (study.work, *study.work.absolute().parents) if p.exists())
    lines.append(f"{study.work} holds {held / 1e9:.1f} GB; {shutil.disk_usage(disk).free / 1e9:.1f} GB free on its disk "
                 "(the whole study ends near 23 GB: see the docstring)")  # fmt: skip
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------- the CLI


def _override(text: str) -> tuple[str, object]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"--set takes KEY=VALUE (a RunConfig key), got {text!r}")
    return key, yaml.safe_load(value)


def _parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--preset", default="cpu-study", choices=tuple(PRESETS))
    common.add_argument("--model", default=EMBEDDED)
    common.add_argument(
        "--work", type=Path, default=Path("runs/study"), help="run folders (checkpoints, GGUF)"
    )
    common.add_argument("--results", type=Path, default=RESULTS_DIR, help="results JSONs (committed)")
    common.add_argument(
        "--decision-cases", type=int, default=DECISION_CASES, help="decision evaluation cases"
    )
    common.add_argument("--mlp-align", type=int, default=MLP_ALIGN, help="kept MLP widths a multiple of this")
    common.add_argument("--decision-work", type=Path, help="the decision arms' run folders, if not in --work "
                        "(a study of MPC variants reads another study's decision models)")  # fmt: skip
    common.add_argument("--set", type=_override, action="append", default=[], metavar="KEY=VALUE",
                        help="a RunConfig setting for every arm (repeatable)")  # fmt: skip
    seeded = argparse.ArgumentParser(add_help=False)
    seeded.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="action", required=True)
    train = sub.add_parser("run", parents=[common, seeded], help="train and evaluate arms (resumable)")
    train.add_argument("--module", default="mpc", choices=MODULES)
    train.add_argument("--arms", nargs="*", help="recipe@ratio (or dense), run in this order; default: all")
    train.add_argument("--ratios", type=float, nargs="+", default=list(RATIOS))
    train.add_argument("--rebuild", action="store_true", help="train again the dense and bpf-sft-rl arms whose "
                       "results are in but whose run folders lost their models (the cascade and deployment read "
                       "them); their results files are kept")  # fmt: skip
    train.add_argument(
        "--keep-all", action="store_true", help="keep every checkpoint and model of finished arms"
    )
    sub.add_parser("plan", parents=[common, seeded], help="what is not run yet, with its commands")
    llama = argparse.ArgumentParser(add_help=False)
    llama.add_argument("--threads", type=int, default=1, help="llama.cpp threads (1: stable on shared cores)")
    cascade = sub.add_parser("cascade", parents=[common, seeded, llama], help="the decision -> MPC pairs")
    cascade.add_argument("--pairs", nargs="+", metavar="D/M", help="decision/MPC ratios, e.g. 0.3/0.1; "
                         "default: " + " ".join(f"{d:g}/{m:g}" for d, m in CASCADE_PAIRS))  # fmt: skip
    cascade.add_argument("--align-mlp", type=int, default=0, help="export's MLP padding (0: none)")
    cascade.add_argument("--latency-cases", type=int, default=20, help="cascade cases timed on llama.cpp")
    cascade.add_argument("--n-ctx", type=int, default=4096, help="llama.cpp context of each stage")
    deploy = sub.add_parser("deploy", parents=[common, llama], help="llama.cpp table of the trained models")
    deploy.add_argument("--modules", nargs="+", default=list(MODULES), choices=MODULES)
    deploy.add_argument("--seed", type=int, default=0, help="the seed whose trained models are measured")
    deploy.add_argument("--ratios", type=float, nargs="+", default=DEPLOY_RATIOS)
    deploy.add_argument("--align-mlp", type=int, nargs="+", default=[0, 256], help="exports to compare")
    deploy.add_argument("--n-prompt", type=int, default=128)
    deploy.add_argument("--n-gen", type=int, default=64)
    deploy.add_argument("--repetitions", type=int, default=7)
    show = sub.add_parser("report", parents=[common], help="every table and figure from --results")
    show.add_argument("--figures", type=Path, default=Path("docs/figures"), help="folder of the figures")
    return parser


def _pairs(texts: list[str] | None, parser) -> list[tuple[float, float]]:
    if not texts:
        return list(CASCADE_PAIRS)
    pairs = []
    for text in texts:
        try:
            d, m = (float(v) for v in text.split("/"))
        except ValueError:
            d = m = -1.0
        if not (0 <= d < 1 and 0 <= m < 1):
            parser.error(f"pair {text!r}: expected decision/MPC ratios in [0, 1), e.g. 0.3/0.1")
        pairs.append((d, m))
    return pairs


def main(argv: list[str] | None = None) -> None:
    parser = _parser()
    args = parser.parse_args(argv)
    study = Study(args.preset, args.model, args.work, args.results, args.decision_cases, args.mlp_align,
                  dict(args.set), getattr(args, "keep_all", False), args.decision_work)  # fmt: skip
    if args.action == "report":
        print(report(study.results, args.figures))
        return
    try:
        study.config("mpc", "bpf-sft-rl", 0.2, 0)  # bad settings fail here, before any work
    except ValueError as error:
        parser.error(str(error))
    if study.decision_cases < DECISION_CASES:
        print(f"warning: {study.decision_cases} decision cases, fewer than the study's {DECISION_CASES}")
    if args.action == "plan":
        print(plan(study, args.seeds))
    elif args.action == "run":
        chosen = [parse_arm(arm, parser) for arm in args.arms] if args.arms else arms(args.ratios)
        for seed in args.seeds:
            for recipe, ratio in chosen:
                print(run_arm(study, args.module, recipe, ratio, seed, args.rebuild))
    elif args.action == "cascade":
        for seed in args.seeds:
            for d, m in _pairs(args.pairs, parser):
                run_pair(study, d, m, seed, args)
            time_pairs(study, seed, args)
    elif args.action == "deploy":
        for module in args.modules:
            run_deploy(study, module, args.seed, args)


if __name__ == "__main__":
    main()
