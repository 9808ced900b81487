"""``BPFCallback``: prune on a schedule inside HF ``Trainer``, TRL ``SFTTrainer`` and ``GRPOTrainer``.

The callback prunes in ``on_step_end`` once ``state.global_step`` reaches an event of its stage (after the
optimizer step and ``zero_grad``), carries the optimizer state to the kept entries (the optimizer and LR
scheduler objects stay the same, so the scheduler keeps its position), and logs a report (``logging`` logger
``bpf_prune``, ``state.log_history`` and, once attached to its trainer with :meth:`BPFCallback.attach`, the
trainer's ``report_to`` trackers: TensorBoard, W&B, trackio...). Under GRPO (``args`` has
``steps_per_generation``) an event waits for the next generation boundary, so buffered rollouts and their old
log-probs never straddle a pruning event.
An ``rl`` callback also applies the schedule's ``post`` events when training ends. In unstructured mode the
masks are re-applied after every optimizer step. A run resumed from a checkpoint skips the events its model
already holds, judged by the model's pruned ratio (a checkpoint written while an event waited for its
generation boundary holds the unpruned model, so the event still applies at the next boundary).

More than one process (``accelerate launch``): callbacks receive the unwrapped model but not the trainer,
and the DDP wrapper the trainer built must follow every cut, so call :meth:`BPFCallback.attach` with the
trainer before ``trainer.train()``. Every rank then prunes the same groups (scores averaged over the ranks,
agreement checked around each event; see :mod:`bpf_prune.distributed`), the same
``DistributedDataParallel`` object gets a new reducer (``trainer.model_wrapped`` stays valid) and every
rank's optimizer carries its state. DeepSpeed, FSDP and other sharding engines fail in ``on_train_begin``.
"""

from __future__ import annotations

import logging
import warnings

from torch.nn.parallel import DistributedDataParallel
from transformers import TrainerCallback

from . import distributed
from .importance import LossFn
from .pruner import RATIO_TOLERANCE, PruneConfig, Pruner, PruneReport
from .schedules import PruneEvent, Schedule

logger = logging.getLogger("bpf_prune")

CALLBACK_STAGES = ("sft", "rl")


def at_generation_boundary(args, global_step: int) -> bool:
    """Whether GRPO will generate fresh rollouts for the step after ``global_step`` (always True elsewhere)."""
    per_generation = getattr(args, "steps_per_generation", None)
    if per_generation is None:
        return True
    every = per_generation * getattr(args, "num_iterations", 1)
    return global_step * args.gradient_accumulation_steps % every == 0


class BPFCallback(TrainerCallback):
    """Prune ``model`` during training at the events of ``schedule`` that belong to ``stage``.

    ``loss_fn(model) -> loss`` scores the groups (required for Taylor importance; for RL pass e.g. the NLL of
    recent high-reward rollouts). Other keywords are :class:`bpf_prune.PruneConfig` fields.
    ``reports`` lists one :class:`bpf_prune.PruneReport` per event applied. With more than one process,
    :meth:`attach` the callback to its trainer.
    """

    def __init__(self, schedule: Schedule, stage: str, loss_fn: LossFn | None = None, **prune_options):
        if not isinstance(schedule, Schedule):
            raise TypeError(
                f"schedule must be a bpf_prune Schedule (see bpf_prune.schedules), got {schedule!r}"
            )
        if stage not in CALLBACK_STAGES:
            raise ValueError(f"stage={stage!r}: must be one of {CALLBACK_STAGES} (post events run in 'rl')")
        self.config = PruneConfig.from_options(**prune_options)
        if self.config.importance == "taylor" and loss_fn is None:
            raise ValueError("importance='taylor' needs loss_fn(model) -> loss tensor")
        self.pending: list[PruneEvent] = list(schedule.for_stage(stage))
        self.post: list[PruneEvent] = list(schedule.for_stage("post")) if stage == "rl" else []
        if not self.pending and not self.post:
            raise ValueError(f"schedule {schedule.name!r} has no events in stage {stage!r}")
        self.schedule, self.stage, self.loss_fn = schedule, stage, loss_fn
        self.pruner: Pruner | None = None
        self.reports: list[PruneReport] = []
        self.trainer = None

    def attach(self, trainer) -> BPFCallback:
        """Let the callback reach ``trainer.model_wrapped`` (required with more than one process) and send its
        reports to the trainer's loggers (``report_to``), which callbacks cannot reach on their own.

        Adds the callback to the trainer's callbacks if it is not there yet; returns the callback.
        """
        self.trainer = trainer
        if self not in trainer.callback_handler.callbacks:
            trainer.add_callback(self)
        return self

    def on_train_begin(self, args, state, control, model=None, **kwargs):
        wrapped = model if self.trainer is None else self.trainer.model_wrapped
        distributed.check_engine(wrapped)
        if args.world_size > 1 and not isinstance(wrapped, DistributedDataParallel):
            if self.trainer is None:
                raise ValueError(
                    f"BPFCallback with {args.world_size} processes needs the trainer's DDP wrapper, which "
                    "callbacks do not receive: call callback.attach(trainer) before trainer.train()"
                )
            raise NotImplementedError(
                f"BPFCallback with {args.world_size} processes expects trainer.model_wrapped to be a "
                f"DistributedDataParallel, got {type(wrapped).__name__}: {distributed.USE_INSTEAD}"
            )
        late = [event for event in self.pending if event.step > state.max_steps]
        if late:
            raise ValueError(
                f"schedule {self.schedule.name!r}: {', '.join(map(str, late))} is after the last step "
                f"({state.max_steps}) of this {self.stage} run"
            )
        ddp = isinstance(wrapped, DistributedDataParallel)
        self.pruner = Pruner(wrapped if ddp else model, self.loss_fn, config=self.config)
        # A resumed run holds the events its checkpoint's model already has. The step cannot tell: a GRPO event
        # waits for a generation boundary, so a checkpoint saved after its step may still be unpruned.
        self.pending = [event for event in self.pending if not self._held(event)]
        if self.config.mode == "unstructured":
            self.pruner.apply_masks()

    def _held(self, event: PruneEvent) -> bool:
        """Whether the model is already pruned to ``event``'s ratio, within :data:`RATIO_TOLERANCE` (or half
        the gap to the schedule's previous ratio, when events are closer than that)."""
        events = self.schedule.events
        previous = events[events.index(event) - 1].ratio if events.index(event) else 0.0
        return self.pruner.ratio >= event.ratio - min(RATIO_TOLERANCE, (event.ratio - previous) / 2)

    def on_optimizer_step(self, args, state, control, **kwargs):
        if self.config.mode == "unstructured":
            self.pruner.apply_masks()

    def on_step_end(self, args, state, control, optimizer=None, **kwargs):
        due = [event for event in self.pending if event.step <= state.global_step]
        if due and at_generation_boundary(args, state.global_step):
            self.pending = self.pending[len(due) :]
            self._prune(due[-1], args, state, control, optimizer)

    def on_train_end(self, args, state, control, optimizer=None, **kwargs):
        if self.pending:
            warnings.warn(
                f"{', '.join(map(str, self.pending))} not applied during training (no generation boundary "
                "after it, or training stopped early): applied now, at the end",
                stacklevel=2,
            )
        events, self.pending, self.post = self.pending + self.post, [], []
        if events:
            self._prune(events[-1], args, state, control, optimizer)

    def _prune(self, event: PruneEvent, args, state, control, optimizer) -> None:
        report = self.pruner.prune_to(event.ratio, optimizer=optimizer)
        self.reports.append(report)
        logger.info(
            "%s %s at global step %d: %s", self.schedule.name, event, state.global_step, report.summary()
        )
        logs = report.as_log()
        state.log_history.append({**logs, "step": state.global_step})
        if self.trainer is not None:
            should_log = control.should_log  # the handler's on_log clears it; the step's own log is still due
            self.trainer.callback_handler.on_log(args, state, control, logs)
            control.should_log = should_log
