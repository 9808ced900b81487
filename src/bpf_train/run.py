"""A whole run: data, SFT, GRPO (with the recipe's pruning events), recovery, evaluation, results.

The run folder holds everything, so an interrupted run resumes where it stopped::

    runs/<name>/config.yaml          the configuration (a different one in the same folder is refused)
    runs/<name>/sft/                 SFT checkpoints, log.json, final/ (the model after SFT)
    runs/<name>/rl/                  GRPO checkpoints, log.json, final/
    runs/<name>/recovery/            ptp+r only
    runs/<name>/results.json         evaluation, sizes, pruning reports, timings, versions
    runs/<name>/reward_curve.png     RL reward with the pruning events marked
    runs/<name>/run.lock             while a process trains there: its PID, host, start, command

A finished stage (its ``final/`` exists) is skipped, and so is every stage before the last finished one (a
stage copied from another run needs none of them); a stage with checkpoints resumes from the newest.
Nothing finished is overwritten unless ``config.overwrite`` is set.
"""

from __future__ import annotations

import contextlib
import importlib.metadata
import json
import shutil
import sys
import time
from pathlib import Path

from accelerate import PartialState

from bpf_prune import count_parameters
from bpf_train import data, recipes
from bpf_train.config import CONFIG_VERSION, RunConfig
from bpf_train.evaluate import evaluate_decision, evaluate_mpc
from bpf_train.lock import LOCK, run_lock
from bpf_train.models import load_model_and_tokenizer, load_tokenizer
from bpf_train.progress import RichProgress, console, summary_table, track
from bpf_train.rewards import ZERO_STD
from bpf_train.stages import FINAL, load_model, run_rl, run_sft, stage_seconds
from bpf_train.tracking import report_evaluation

RESULTS = "results.json"
LOCAL_KEYS = ("overwrite", "run_dir", "report_to")
"""Settings that do not change what a run trains (a run folder may be moved, or re-run with --overwrite)."""
STAGE_ORDER = ("sft", "rl", "recovery", "eval")


def prepare_folder(config: RunConfig) -> Path:
    """Create or check the run folder: refuse another config's or version's folder, and finished results.

    Holds the folder's lock (:func:`bpf_train.lock.run_lock`) while it checks and, with ``overwrite``,
    empties the folder; refused at once while another process trains there.
    """
    folder = config.folder
    with run_lock(folder):
        saved = folder / "config.yaml"
        if saved.is_file():
            previous = RunConfig.load(saved)  # raises on another version
            finished = (folder / RESULTS).is_file()
            old, new = previous.to_dict(), config.to_dict()
            changed = sorted(k for k in new if k not in LOCAL_KEYS and old.get(k) != new[k])
            if config.overwrite:
                _empty(folder)
            elif changed:
                raise ValueError(
                    f"{folder} holds a run with another configuration (differs in {', '.join(changed)}); "
                    "choose another --run-dir, or pass --overwrite to replace it"
                )
            elif finished:
                raise ValueError(
                    f"{folder} holds a finished run ({RESULTS}); pass --overwrite to train it again"
                )
        elif any(path.name != LOCK for path in folder.iterdir()):
            if not config.overwrite:
                raise ValueError(f"{folder} exists and is not a bpf-train run folder; choose another --run-dir")
            _empty(folder)
        config.save(saved)
    return folder


def final_model(run_dir: Path) -> Path:
    """The model a run ended with (the last finished stage's ``final/``)."""
    for stage in ("recovery", "rl", "sft"):
        if (run_dir / stage / FINAL).is_dir():
            return run_dir / stage / FINAL
    raise FileNotFoundError(
        f"{run_dir} has no finished stage (no */{FINAL}/ folder): train it with bpf-train run"
    )


def load_final(run_dir: Path):
    """A run's configuration, the model it ended with (:func:`final_model`) and that model's tokenizer."""
    config = RunConfig.load(run_dir / "config.yaml")
    path = final_model(run_dir)
    return config, load_model(path, config), load_tokenizer(str(path))


def _empty(folder: Path) -> None:
    """Delete everything in ``folder`` but its lock file."""
    for path in folder.iterdir():
        if path.name == LOCK:
            continue
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        else:
            path.unlink()


def _versions() -> dict[str, str]:
    names = (
        "before-parc-ferme",
        "torch",
        "transformers",
        "trl",
        "peft",
        "casadi",
        "gymnasium",
        "llama-cpp-python",
    )
    found = {}
    for name in names:
        try:
            found[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            found[name] = "not installed"
    return found


def run(config: RunConfig, until: str = "eval") -> dict | None:
    """Run (or resume) ``config`` up to and including stage ``until`` ('sft', 'rl', 'recovery', 'eval').

    The main process holds the run folder's lock throughout (:func:`bpf_train.lock.run_lock`): a second
    run on the folder is refused at once, naming this one.
    """
    if until not in STAGE_ORDER:
        raise ValueError(f"until={until!r}: choose one of {', '.join(STAGE_ORDER)}")
    state = PartialState()  # one process, or one of the ranks of `accelerate launch`
    with run_lock(config.folder) if state.is_main_process else contextlib.nullcontext():
        return _run(config, until, state)


def _run(config: RunConfig, until: str, state: PartialState) -> dict | None:
    with state.main_process_first():
        folder = prepare_folder(config) if state.is_main_process else config.folder
    schedule = recipes.schedule(config)
    model, tokenizer = load_model_and_tokenizer(config.model, config.dtype)
    dense = count_parameters(model)
    seconds: dict[str, float] = {}
    logs: dict[str, list] = {}
    stages = recipes.stages(config)
    finished = [stage for stage in stages if (folder / stage / FINAL).is_dir()]
    first = stages.index(finished[-1]) if finished else 0  # the stages before it are not needed
    for index, stage in enumerate(stages):
        stage_dir = folder / stage
        started = time.perf_counter()
        if index < first:  # only its log is read, if it has one (a later stage may come from another run)
            if (stage_dir / "log.json").is_file():
                logs[stage] = json.loads((stage_dir / "log.json").read_text())
        elif (stage_dir / FINAL).is_dir():
            model = load_model(stage_dir / FINAL, config)
            logs[stage] = json.loads((stage_dir / "log.json").read_text())
        else:
            console.rule(f"[bold]{stage}")
            model, logs[stage] = _train(stage, model, tokenizer, config, schedule, stage_dir, state)
            if state.is_main_process:
                (stage_dir / "log.json").write_text(json.dumps(logs[stage], indent=1))
        if stage in logs:
            seconds[stage] = stage_seconds(logs[stage]) or time.perf_counter() - started
        if stage == until:
            return None
    if not state.is_main_process:  # evaluation and results belong to the main process
        return None
    console.rule("[bold]evaluation")
    started = time.perf_counter()
    evaluation = (
        evaluate_mpc(model, tokenizer, config)
        if config.module == "mpc"
        else evaluate_decision(model, tokenizer, config)
    )
    seconds["eval"] = time.perf_counter() - started
    last_step = max((entry.get("step", 0) for log in logs.values() for entry in log), default=0)
    report_evaluation(config, folder, evaluation, last_step)
    results = {
        "module": config.module,
        "recipe": config.recipe,
        "target": config.target,
        "seed": config.seed,
        "model": config.model,
        "params": count_parameters(model),
        "params_dense": dense,
        "pruning": [
            entry for log in logs.values() for entry in log if any(k.startswith("prune/") for k in entry)
        ],
        "eval": evaluation,
        "frac_reward_zero_std": {  # per GRPO step, on the groups as generated (bpf_train.rewards)
            stage: [entry[ZERO_STD] for entry in log if ZERO_STD in entry]
            for stage, log in logs.items()
            if stage != "sft"
        },
        "seconds": seconds,
        "config": config.to_dict(),
        "config_version": CONFIG_VERSION,
        "command": " ".join(sys.argv),
        "versions": _versions(),
    }
    (folder / RESULTS).write_text(json.dumps(results, indent=1, default=str))
    from bpf_train.plots import reward_curve

    reward_curve(folder)
    console.print(summary_table(results))
    return results


def _train(stage: str, model, tokenizer, config: RunConfig, schedule, folder: Path, state: PartialState):
    folder.mkdir(parents=True, exist_ok=True)
    # Every rank builds the same (seeded) data; the main process first, so it alone fills the teacher cache.
    with state.main_process_first():
        if stage == "sft":
            examples = data.sft_examples(
                config.module,
                config.sft_examples,
                config.env_kwargs("train"),
                config.seed,
                config.teacher_budget,
                progress=track,
                teacher=config.teacher,
            )
        else:
            rows = grpo_rows(config, stage, state.num_processes, progress=track)
    if stage == "sft":
        return run_sft(model, tokenizer, config, examples, schedule, folder, RichProgress("SFT"))
    return run_rl(
        model,
        tokenizer,
        config,
        rows,
        schedule if stage == "rl" else None,
        folder,
        config.grpo_steps(stage),
        RichProgress(stage.upper()),
    )


def grpo_rows(config: RunConfig, stage: str = "rl", processes: int = 1, progress=None) -> list[dict]:
    """The prompts a GRPO stage ('rl' or 'recovery') trains on, ``processes`` ranks' worth: seeded apart from
    the SFT examples and from each other."""
    return data.rl_prompts(
        config.module,
        config.grpo_steps(stage) * config.rl_prompts_per_step * processes,
        config.env_kwargs("train"),
        seed=config.seed + (1 if stage == "rl" else 2),
        progress=progress,
    )
