"""The study's arms: train one, sharing steps with arms already trained, free what no later part reads."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from bpf_train import recipes
from bpf_train.config import RunConfig
from bpf_train.lock import run_lock
from bpf_train.rewards import ROLLOUTS
from bpf_train.run import LOCAL_KEYS, RESULTS, prepare_folder, run
from bpf_train.stages import FINAL, last_checkpoint, stage_seconds
from bpf_train.study.results import score, without_lists, write
from bpf_train.study.settings import (
    CHECKPOINTS,
    KEPT_MODELS,
    REBUILT,
    SCRIPT,
    SHARED,
    SHARED_SFT,
    Study,
    arm_label,
)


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
    """Copy into a new arm's folder the steps it shares with arms already trained (ptp, ptp+r and bpf-rl: the
    dense arm's SFT; ptp: the dense arm's last RL checkpoint; ptp+r: ptp's RL stage), where their settings
    match; returns and records (``shared.json``) what it took: stage -> source run, steps and seconds."""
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
    if recipe in SHARED_SFT and not (folder / "rl").exists() and lacks_shared_models(study, module, recipe, seed):
        # it would train the steps it shares again, on its own clock
        raise SystemExit(f"{folder.name} shares the dense arm's steps, but {study.work} no longer holds its "
                         "models; train them again first: "
                         + "; ".join(rebuild_commands(study, [(module, "dense", 0.0, seed)])))  # fmt: skip
    if not (folder / RESULTS).is_file() or again:
        with run_lock(folder):  # the steps copied in by share() are the arm's too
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
    summary["eval"] = without_lists(results["eval"])
    summary["shared"] = shared
    summary["own_seconds"] = {
        stage: max(0.0, seconds - shared.get(stage, {}).get("seconds", 0.0))
        for stage, seconds in results["seconds"].items()
    }
    write(out, summary)
    return out


def lacks_shared_models(study: Study, module: str, recipe: str, seed: int) -> bool:
    """Whether the dense arm's results exist but its folder lacks a model the arm ``recipe`` copies from it: its
    SFT model (ptp, ptp+r, bpf-rl) and, for ptp, its RL model. A dense arm being trained again serves bpf-rl
    and ptp+r as soon as its SFT stage is done."""
    dense = study.folder(module, "dense", 0.0, seed)
    stages = ("sft", "rl") if recipe == "ptp" else ("sft",)
    return study.result(module, "dense", 0.0, seed).is_file() and not all(
        (dense / stage / FINAL).is_dir() for stage in stages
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
