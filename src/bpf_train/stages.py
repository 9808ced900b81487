"""The two training stages, SFT and GRPO, on TRL's trainers, with pruning events as a callback.

Each stage trains in its own folder with checkpoints every ``save_steps``; an interrupted stage resumes
from its last checkpoint, pruned architecture and optimizer state included (the model is rebuilt from
the checkpoint's config with :func:`bpf_prune.load_pruned` before TRL restores the optimizer). A checkpoint
that cannot be read is set aside and the one before it resumed from (:func:`resume_point`).
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import json
import math
import pickle
import re
import shutil
import tempfile
import time
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import torch
from accelerate import PartialState
from datasets import Dataset
from safetensors import SafetensorError
from transformers import TrainerCallback
from transformers.trainer_pt_utils import safe_globals

from bpf_prune import BPFCallback, Schedule, load_pruned, save_uniform
from bpf_train.config import RunConfig
from bpf_train.rewards import EnvRewards
from bpf_train.speedups.decoding import fast_decoding
from bpf_train.speedups.generation import share_prompt_forward, share_prompt_prefill
from bpf_train.speedups.lm_head import labelled_positions_only

FINAL = "final"
"""Sub-folder holding a finished stage's model and tokenizer."""
REFERENCE = "reference"
"""Sub-folder of an RL stage holding its starting model, GRPO's KL reference (``beta > 0``)."""


class StepTimes(TrainerCallback):
    """Adds ``time/generation`` and ``time/rewards`` (seconds spent in them since the last log) to the
    trainer's log, next to TRL's ``step_time``; pruning events log their own ``prune/seconds``."""

    def __init__(self):
        self.spent = {"generation": 0.0, "rewards": 0.0}

    def timed(self, function, phase: str):
        """``function`` wrapped so that its wall time counts towards ``phase``."""

        @functools.wraps(function)
        def wrapper(*args, **kwargs):
            started = time.perf_counter()
            try:
                return function(*args, **kwargs)
            finally:
                self.spent[phase] += time.perf_counter() - started

        return wrapper

    def on_log(self, args, state, control, logs=None, **kwargs):
        if logs and "step_time" in logs and state.log_history:
            state.log_history[-1].update({f"time/{phase}": seconds for phase, seconds in self.spent.items()})
            self.spent = dict.fromkeys(self.spent, 0.0)


class GroupSpread(TrainerCallback):
    """Adds the rewards' within-group spread of every term (:meth:`EnvRewards.pop_spread`) to each GRPO
    log entry: where the learning signal comes from, driving or form."""

    def __init__(self, rewards: EnvRewards):
        self.rewards = rewards

    def on_log(self, args, state, control, logs=None, **kwargs):
        if logs and "step_time" in logs and state.log_history:
            state.log_history[-1].update(self.rewards.pop_spread())


class StageClock(TrainerCallback):
    """Adds ``time/stage`` to every log entry: the seconds this stage has trained so far, summed over the
    invocations that resumed it (the count up to a checkpoint comes back with its restored log)."""

    def on_train_begin(self, args, state, control, **kwargs):
        self.started, self.before = time.perf_counter(), None

    def on_log(self, args, state, control, logs=None, **kwargs):
        if self.before is None:  # the first log of this invocation: everything before it was restored
            self.before = stage_seconds(state.log_history[:-1]) or 0.0
        state.log_history[-1]["time/stage"] = self.before + time.perf_counter() - self.started


def stage_seconds(log: list[dict]) -> float | None:
    """A stage's training seconds over all its invocations, from its log (None for logs without them)."""
    return max((entry["time/stage"] for entry in log if "time/stage" in entry), default=None)


class KeepRollouts(TrainerCallback):
    """Saves the rewards' recent scored batches into every checkpoint the trainer writes."""

    def __init__(self, rewards: EnvRewards):
        self.rewards = rewards

    def on_save(self, args, state, control, **kwargs):
        if state.is_world_process_zero:
            self.rewards.save_recent(Path(args.output_dir) / f"checkpoint-{state.global_step}")


def _checkpoints(folder: Path) -> list[Path]:
    """The ``checkpoint-N`` folders in ``folder``, newest first."""
    found = [path for path in folder.glob("checkpoint-*") if re.fullmatch(r"checkpoint-\d+", path.name)]
    return sorted(found, key=lambda path: int(path.name.split("-")[1]), reverse=True)


def _complete(checkpoints: list[Path]) -> Iterator[Path]:
    """The complete ones of ``checkpoints``. The trainer writes ``trainer_state.json`` last, so a checkpoint
    without it was cut off while saving (a full disk, a kill): it is skipped with a warning."""
    for checkpoint in checkpoints:
        if (checkpoint / "trainer_state.json").is_file():
            yield checkpoint
        else:
            warnings.warn(f"{checkpoint} is incomplete (no trainer_state.json): skipped", stacklevel=3)


def last_checkpoint(folder: Path) -> Path | None:
    """The newest complete ``checkpoint-N`` in ``folder``, if any (one cut off while saving is skipped)."""
    return next(_complete(_checkpoints(folder)), None)


UNREADABLE = (OSError, EOFError, ValueError, RuntimeError, pickle.UnpicklingError, SafetensorError)
"""What reading a damaged checkpoint raises (truncated or missing files, a broken JSON, zip or pickle)."""


def _load_checkpoint(checkpoint: Path, config: RunConfig):
    """The model of ``checkpoint``, once every state the trainer restores from it has been read: each JSON
    file (trainer state, rollouts) and each ``.pt``/``.pth`` (optimizer, scheduler, RNG; an optimizer state a
    study deleted on purpose is simply absent). Raises one of :data:`UNREADABLE`."""
    for path in sorted(checkpoint.glob("*.json")):
        json.loads(path.read_text())
    with safe_globals():  # what the trainer allows in them (numpy's RNG state)
        for path in sorted([*checkpoint.glob("*.pt"), *checkpoint.glob("*.pth")]):
            torch.load(path, map_location="cpu", mmap=True, weights_only=True)  # mmap: reads the index only
    return load_model(checkpoint, config)


def resume_point(folder: Path, config: RunConfig):
    """The newest checkpoint of a stage that can be resumed from and its model, or None: start at step 0.

    A checkpoint that does not load is renamed ``unreadable-checkpoint-N`` (out of the trainer's checkpoint
    rotation) with a warning naming it and the reason, and the one before is tried; when checkpoints were
    there but none loads, a warning says that the stage starts over.
    """
    found = _checkpoints(folder)
    for checkpoint in _complete(found):
        try:
            return checkpoint, _load_checkpoint(checkpoint, config)
        except UNREADABLE as error:
            aside = folder / f"unreadable-{checkpoint.name}"
            for number in itertools.count(2):
                if not aside.exists():
                    break
                aside = folder / f"unreadable-{checkpoint.name}-{number}"
            checkpoint.rename(aside)
            warnings.warn(
                f"{checkpoint} cannot be resumed from ({type(error).__name__}: {error}); moved to "
                f"{aside.name}, trying the checkpoint before it",
                stacklevel=2,
            )
    if found:
        warnings.warn(f"{folder} has no readable checkpoint: the stage starts over from step 0", stacklevel=2)
    return None


def load_model(path: Path, config: RunConfig):
    """A (possibly pruned) model saved by a stage or a checkpoint."""
    return load_pruned(path, dtype=getattr(torch, config.dtype)).train()


def _common(config: RunConfig, folder: Path, steps: int, learning_rate: float) -> dict:
    cuda = torch.cuda.is_available()
    return {
        "output_dir": str(folder),
        "max_steps": steps,
        "learning_rate": learning_rate,
        "lr_scheduler_type": "cosine",
        "warmup_steps": max(1, steps // 20),
        "max_grad_norm": config.max_grad_norm,
        "logging_steps": 1,
        "save_steps": config.save_steps,
        "save_total_limit": 2,
        "report_to": config.report_to,
        "seed": config.seed,
        "use_cpu": not cuda,
        "bf16": cuda and (config.dtype == "bfloat16" or config.mixed_precision == "bf16"),
        "fp16": cuda and config.dtype == "float16",
        "activation_checkpointing": False,
        "disable_tqdm": True,
        "ddp_find_unused_parameters": False,
    }


def _prune_callbacks(config: RunConfig, schedule: Schedule | None, stage: str, loss_fn) -> list[BPFCallback]:
    if schedule is None or not (schedule.for_stage(stage) or (stage == "rl" and schedule.for_stage("post"))):
        return []
    options = {**dataclasses.asdict(config.prune), "seed": config.seed}
    return [BPFCallback(schedule, stage=stage, loss_fn=loss_fn, **options)]


def _answer_ids(tokenizer, example: dict) -> list[int]:
    """An SFT example's answer as the model learns it: its tokens and the end-of-sequence token."""
    return tokenizer(example["completion"][0]["content"], add_special_tokens=False)["input_ids"] + [
        tokenizer.eos_token_id
    ]


def completion_loss(tokenizer, examples: list[dict], max_length: int):
    """SFT-stage importance loss: the next-token loss on the answers of a few SFT examples."""
    batch = []
    for example in examples:
        context = tokenizer.apply_chat_template(example["prompt"], tokenize=False, add_generation_prompt=True)
        prompt_ids = tokenizer(context, add_special_tokens=False)["input_ids"]
        answer_ids = _answer_ids(tokenizer, example)
        ids = (prompt_ids + answer_ids)[-max_length:]
        labels = ([-100] * len(prompt_ids) + answer_ids)[-max_length:]
        batch.append((torch.tensor([ids]), torch.tensor([labels])))

    def loss_fn(model: torch.nn.Module) -> torch.Tensor:
        device = next(model.parameters()).device
        total = 0.0
        for ids, labels in batch:
            total = total + model(input_ids=ids.to(device), labels=labels.to(device)).loss
        return total / len(batch)

    return loss_fn


def warn_long_answers(tokenizer, examples: list[dict], limit: int) -> int:
    """Warn if SFT answers (with the end-of-sequence token) are longer than ``limit``, the completion tokens
    that generation (GRPO and the evaluation) allows: the model would learn answers that generation cuts off
    before their parameter dict closes. Returns how many are."""
    lengths = [len(_answer_ids(tokenizer, example)) for example in examples]
    longer = sum(length > limit for length in lengths)
    if longer:
        warnings.warn(
            f"{longer} of {len(examples)} SFT answers are longer than max_completion_length={limit} tokens "
            f"(the longest: {max(lengths)}); generation cuts such answers off unparsed: raise "
            "--max-completion-length",
            stacklevel=2,
        )
    return longer


def run_sft(
    model,
    tokenizer,
    config: RunConfig,
    examples: list[dict],
    schedule: Schedule | None,
    folder: Path,
    *extra_callbacks,
):
    """SFT for ``config.sft_steps`` steps; returns the trained (and maybe pruned) model and the log."""
    from trl import SFTConfig, SFTTrainer

    warn_long_answers(tokenizer, examples, config.completion_tokens)
    resume, model = _resume(folder, config, model)
    calibration = completion_loss(tokenizer, examples[: config.calibration_samples], config.max_length)
    micro = min(config.micro_batch_size, config.sft_batch_size)
    args = SFTConfig(
        per_device_train_batch_size=micro,
        gradient_accumulation_steps=max(1, config.sft_batch_size // micro),
        max_length=config.max_length,
        completion_only_loss=True,
        **_common(config, folder, config.sft_steps, config.sft_learning_rate),
    )
    prune = _prune_callbacks(config, schedule, "sft", calibration)
    trainer = SFTTrainer(
        model=model,
        args=args,
        train_dataset=Dataset.from_list(examples),
        processing_class=tokenizer,
        callbacks=[*prune, StageClock(), *extra_callbacks],
        peft_config=_lora(config) if resume is None else None,
    )
    return _fit(trainer, prune, resume, tokenizer, folder, config.mixed_precision)


def run_rl(
    model,
    tokenizer,
    config: RunConfig,
    rows: list[dict],
    schedule: Schedule | None,
    folder: Path,
    steps: int,
    *extra_callbacks,
):
    """GRPO for ``steps`` steps against the env's rewards; returns the model and the log."""
    from trl import GRPOConfig, GRPOTrainer

    reference = _kl_reference(model, config, folder)
    resume, model = _resume(folder, config, model)
    rewards = EnvRewards(
        config.module, config.reward_workers, config.calibration_samples, **config.env_kwargs("train")
    )
    if resume is not None:
        rewards.load_recent(resume)
    if reference is not None:
        model.config.name_or_path = str(reference)  # where TRL loads its reference model from
    times = StepTimes()
    generate = share_prompt_prefill(model, fast_decoding(model, model.generate))
    model.generate = times.timed(generate, "generation")
    unshare_forward = share_prompt_forward(model.base_model)
    rewards.score = times.timed(rewards.score, "rewards")
    group = config.group_size
    generation = config.rl_prompts_per_step * group
    micro = min(config.micro_batch_size, generation)
    if generation % micro:
        raise ValueError(
            f"micro_batch_size={micro} must divide rl_prompts_per_step * num_generations = {generation}"
        )
    args = GRPOConfig(
        per_device_train_batch_size=micro,
        gradient_accumulation_steps=generation // micro,
        num_generations=group,
        max_completion_length=config.completion_tokens,
        temperature=config.temperature,
        num_iterations=config.num_iterations,
        beta=config.beta,
        scale_rewards=config.scale_rewards,
        **_common(config, folder, steps, config.rl_learning_rate),
    )
    prune = _prune_callbacks(config, schedule, "rl", rewards.rollout_loss(tokenizer))
    trainer = GRPOTrainer(
        model=model,
        reward_funcs=rewards.functions,
        args=args,
        train_dataset=Dataset.from_list(rows),
        processing_class=tokenizer,
        callbacks=[
            *prune,
            times,
            GroupSpread(rewards),
            StageClock(),
            KeepRollouts(rewards),
            *extra_callbacks,
        ],
        peft_config=_lora(config) if resume is None else None,
    )
    try:
        return _fit(trainer, prune, resume, tokenizer, folder, config.mixed_precision)
    finally:
        rewards.close()
        vars(model).pop("generate", None)  # the timing wrapper
        unshare_forward()


def _resume(folder: Path, config: RunConfig, model):
    """The checkpoint to resume from (None: step 0) and the model to train: the checkpoint's, or ``model``.
    The main process looks first, so it alone sets unreadable checkpoints aside."""
    state = PartialState()
    with state.main_process_first():
        found = resume_point(folder, config)
    return found if found is not None else (None, model)


def _kl_reference(model, config: RunConfig, folder: Path) -> Path | None:
    """The stage's starting model as a folder stock ``from_pretrained`` reads (see :func:`bpf_prune.save_uniform`):
    TRL's GRPO loads its KL reference model (``beta > 0``, no LoRA) from ``model.config.name_or_path``.

    Written once, by the main process, before any training, so a resumed stage keeps the same reference.
    """
    if config.beta == 0 or config.lora:
        return None
    reference = folder / REFERENCE
    state = PartialState()
    with state.main_process_first():
        if state.is_main_process and not (reference / "config.json").is_file():
            staging = Path(tempfile.mkdtemp(prefix=".reference-", dir=folder))
            try:
                save_uniform(model, staging)
                staging.rename(reference)
            finally:
                shutil.rmtree(staging, ignore_errors=True)
    return reference


def _lora(config: RunConfig):
    if not config.lora:
        return None
    from peft import LoraConfig

    targets = ["q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"]
    return LoraConfig(
        r=config.lora_r, lora_alpha=config.lora_alpha, target_modules=targets, task_type="CAUSAL_LM"
    )


TRAINING_PASSES = ("compute_loss", "_get_per_token_logps_and_entropies")
"""The trainer methods whose products ``mixed_precision='bf16'`` runs in bfloat16: the loss of either trainer,
and GRPO's log-probabilities of the policy, the old policy and the KL reference. Generation is not among them:
decoding a few rows is bound by reading the weights, and bfloat16 copies made per product only slow it down."""


@contextmanager
def _cpu_autocast(trainer, mixed_precision: str) -> Iterator[None]:
    """While the trainer trains on a CPU with ``mixed_precision='bf16'``, its :data:`TRAINING_PASSES` run
    under ``torch.autocast('cpu', torch.bfloat16)`` (the backward pass follows the forward's casts) and hand
    back their tensors in float32. On CUDA the trainer's own ``bf16`` does it."""
    if mixed_precision != "bf16" or trainer.accelerator.device.type != "cpu":
        yield
        return
    wrapped = [name for name in TRAINING_PASSES if hasattr(trainer, name)]
    for name in wrapped:
        setattr(trainer, name, _in_bfloat16(getattr(trainer, name)))
    try:
        yield
    finally:
        for name in wrapped:
            vars(trainer).pop(name)


def _in_bfloat16(method):
    """``method`` run under CPU bfloat16 autocast, the floating-point tensors it returns in float32."""

    def as_float(value):
        return value.float() if isinstance(value, torch.Tensor) and value.is_floating_point() else value

    @functools.wraps(method)
    def wrapper(*args, **kwargs):
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = method(*args, **kwargs)
        return tuple(map(as_float, out)) if isinstance(out, tuple) else as_float(out)

    return wrapper


def _fit(
    trainer, prune: list[BPFCallback], resume: Path | None, tokenizer, folder: Path, mixed_precision: str
):
    """Train (resuming from ``resume``), then save the final model from the main process only (a save cut
    off, e.g. by a full disk, leaves no ``final`` folder, so the stage resumes from its last checkpoint).

    Pruning callbacks are attached to the trainer: under DDP they re-build the wrapper after each event. TRL's
    fused LM head projects only the answers' positions (:mod:`bpf_train.speedups.lm_head`).
    """
    for callback in prune:
        callback.attach(trainer)
    with labelled_positions_only(), _cpu_autocast(trainer, mixed_precision):
        trainer.train(resume_from_checkpoint=str(resume) if resume else None)
    model = trainer.model
    if hasattr(model, "merge_and_unload"):
        model = model.merge_and_unload()
    accelerator = trainer.accelerator
    accelerator.wait_for_everyone()
    if accelerator.is_main_process:  # written aside and renamed: a stage is finished once its model is whole
        staging = folder / f".{FINAL}-partial"
        shutil.rmtree(staging, ignore_errors=True)
        model.save_pretrained(staging)
        tokenizer.save_pretrained(staging)
        staging.rename(folder / FINAL)
    accelerator.wait_for_everyone()
    log = [
        entry
        for entry in trainer.state.log_history
        if all(not isinstance(v, float) or math.isfinite(v) for v in entry.values())
    ]
    return model, log
