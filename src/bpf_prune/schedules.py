"""When and how much: pruning schedules as data.

A :class:`Schedule` is a list of :class:`PruneEvent` (stage, step, cumulative ratio). An ``sft`` or ``rl`` event
at step ``s`` prunes after ``s`` optimizer steps of that stage have finished (``1 <= s <= stage steps``); a
``post`` event (step 0) prunes once after the RL stage has ended. Ratios are cumulative fractions of the
prunable parameters (see :mod:`bpf_prune.pruner`).

The seed paper's schedules, with its defaults (SFT 200 steps, RL 900 steps) scaled to any step budget:

- :func:`post_training`: one-shot pruning after SFT and RL (PTP; PTP+R adds a recovery RL run afterwards).
- :func:`sft_stage`: one event halfway through SFT (step 100 of 200).
- :func:`bpf_rl`: RL warm-up of 400 of 900 steps, then 3 events 100 steps apart (RL steps 400, 500, 600),
  each adding ``target / 3``.
- :func:`bpf_sft_rl`: ``target / 2`` halfway through SFT, the rest over the 3 RL events.
- :func:`custom`: any event list.

Invalid schedules fail at construction with a message that says what is wrong.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

STAGES = ("sft", "rl", "post")

PAPER_SFT_STEPS = 200
PAPER_SFT_PRUNE_STEP = 100
PAPER_RL_STEPS = 900
PAPER_RL_WARMUP = 400
PAPER_RL_INTERVAL = 100
PAPER_RL_EVENTS = 3


@dataclass(frozen=True)
class PruneEvent:
    """Prune to cumulative ``ratio`` after ``step`` optimizer steps of ``stage`` ('sft' | 'rl' | 'post')."""

    stage: str
    step: int
    ratio: float

    def __post_init__(self):
        if self.stage not in STAGES:
            raise ValueError(f"event stage {self.stage!r}: must be one of {STAGES}")
        if isinstance(self.step, bool) or not isinstance(self.step, int):
            raise ValueError(f"{self.stage} event step {self.step!r}: must be an integer")
        if self.stage == "post" and self.step != 0:
            raise ValueError(f"post event step {self.step}: post-training events have step 0")
        if self.stage != "post" and self.step < 1:
            raise ValueError(
                f"{self.stage} event step {self.step}: must be >= 1 (prune after that many steps)"
            )
        if (
            isinstance(self.ratio, bool)
            or not isinstance(self.ratio, (int, float))
            or not 0 <= self.ratio < 1
        ):
            raise ValueError(
                f"{self.stage} step {self.step}: ratio {self.ratio!r} must be a number in [0, 1)"
            )

    def __str__(self) -> str:
        return f"{self.stage} step {self.step} -> {self.ratio:g}"


@dataclass(frozen=True)
class Schedule:
    """Pruning events in training order with non-decreasing ratios; step budgets bound the steps."""

    name: str
    events: tuple[PruneEvent, ...]
    sft_steps: int | None = None
    rl_steps: int | None = None

    def __post_init__(self):
        object.__setattr__(self, "events", tuple(self.events))
        if not self.events:
            raise ValueError(f"schedule {self.name!r} has no events")
        for budget in ("sft_steps", "rl_steps"):
            value = getattr(self, budget)
            if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
                raise ValueError(f"schedule {self.name!r}: {budget}={value!r} must be a positive integer")
        for event in self.events:
            if not isinstance(event, PruneEvent):
                raise TypeError(f"schedule {self.name!r}: events must be PruneEvent, got {event!r}")
            budget = {"sft": self.sft_steps, "rl": self.rl_steps}.get(event.stage)
            if budget is not None and event.step > budget:
                raise ValueError(
                    f"schedule {self.name!r}: event at {event.stage} step {event.step} is past the end of the "
                    f"{event.stage} stage ({budget} steps)"
                )
        for before, after in zip(self.events, self.events[1:], strict=False):
            if (STAGES.index(after.stage), after.step) <= (STAGES.index(before.stage), before.step):
                raise ValueError(
                    f"schedule {self.name!r}: events must be in training order with distinct steps, "
                    f"but '{after}' follows '{before}'"
                )
            if after.ratio < before.ratio:
                raise ValueError(
                    f"schedule {self.name!r}: ratio decreases from {before.ratio:g} ({before}) to "
                    f"{after.ratio:g} ({after}); ratios are cumulative and pruned structure cannot grow back"
                )

    @property
    def target(self) -> float:
        """The final cumulative ratio."""
        return self.events[-1].ratio

    def for_stage(self, stage: str) -> tuple[PruneEvent, ...]:
        """The events of one stage, in order."""
        if stage not in STAGES:
            raise ValueError(f"stage {stage!r}: must be one of {STAGES}")
        return tuple(event for event in self.events if event.stage == stage)

    def ratio_at(self, stage: str, step: int) -> float | None:
        """The ratio to prune to after ``step`` steps of ``stage``, or None when no event is due there."""
        return next((event.ratio for event in self.for_stage(stage) if event.step == step), None)


def _check_target(target: float) -> None:
    if isinstance(target, bool) or not isinstance(target, (int, float)) or not 0 < target < 1:
        raise ValueError(
            f"target={target!r}: must be a number in (0, 1) (fraction of prunable params removed)"
        )


def _scaled(paper_step: int, paper_budget: int, budget: int) -> int:
    """A paper step moved to another step budget, at least 1."""
    return max(1, round(paper_step * budget / paper_budget))


def _rl_steps(rl_steps: int, events: int, warmup: int | None, interval: int | None) -> list[int]:
    if isinstance(events, bool) or not isinstance(events, int) or events < 1:
        raise ValueError(f"events={events!r}: must be a positive integer")
    warmup = _scaled(PAPER_RL_WARMUP, PAPER_RL_STEPS, rl_steps) if warmup is None else warmup
    interval = _scaled(PAPER_RL_INTERVAL, PAPER_RL_STEPS, rl_steps) if interval is None else interval
    if isinstance(interval, bool) or not isinstance(interval, int) or interval < 1:
        raise ValueError(f"interval={interval!r}: must be a positive integer")
    return [warmup + j * interval for j in range(events)]


def post_training(target: float) -> Schedule:
    """PTP: prune to ``target`` once, after the RL stage."""
    _check_target(target)
    return Schedule("post_training", (PruneEvent("post", 0, target),))


def sft_stage(target: float, sft_steps: int = PAPER_SFT_STEPS, prune_step: int | None = None) -> Schedule:
    """SFT-stage pruning: prune to ``target`` at ``prune_step`` (default: halfway, the paper's 100 of 200)."""
    _check_target(target)
    step = _scaled(PAPER_SFT_PRUNE_STEP, PAPER_SFT_STEPS, sft_steps) if prune_step is None else prune_step
    return Schedule("sft_stage", (PruneEvent("sft", step, target),), sft_steps=sft_steps)


def bpf_rl(
    target: float,
    rl_steps: int = PAPER_RL_STEPS,
    events: int = PAPER_RL_EVENTS,
    warmup: int | None = None,
    interval: int | None = None,
) -> Schedule:
    """BPF-RL: after an RL warm-up, ``events`` events ``interval`` steps apart, each adding ``target/events``.

    ``warmup`` and ``interval`` default to the paper's 400 and 100 of 900 RL steps, scaled to ``rl_steps``.
    """
    _check_target(target)
    steps = _rl_steps(rl_steps, events, warmup, interval)
    return Schedule(
        "bpf_rl",
        tuple(PruneEvent("rl", step, target * (j + 1) / events) for j, step in enumerate(steps)),
        rl_steps=rl_steps,
    )


def bpf_sft_rl(
    target: float,
    sft_steps: int = PAPER_SFT_STEPS,
    rl_steps: int = PAPER_RL_STEPS,
    sft_share: float = 0.5,
    events: int = PAPER_RL_EVENTS,
    sft_prune_step: int | None = None,
    warmup: int | None = None,
    interval: int | None = None,
) -> Schedule:
    """BPF-SFT/RL: ``sft_share * target`` halfway through SFT, then the rest over the BPF-RL events."""
    _check_target(target)
    if isinstance(sft_share, bool) or not isinstance(sft_share, (int, float)) or not 0 < sft_share < 1:
        raise ValueError(f"sft_share={sft_share!r}: must be in (0, 1) (the part of target pruned during SFT)")
    sft = sft_stage(target * sft_share, sft_steps, sft_prune_step).events[0]
    rest = target - sft.ratio
    steps = _rl_steps(rl_steps, events, warmup, interval)
    rl = tuple(PruneEvent("rl", step, sft.ratio + rest * (j + 1) / events) for j, step in enumerate(steps))
    return Schedule("bpf_sft_rl", (sft, *rl), sft_steps=sft_steps, rl_steps=rl_steps)


def custom(
    events: Iterable[PruneEvent | Sequence],
    sft_steps: int | None = None,
    rl_steps: int | None = None,
    name: str = "custom",
) -> Schedule:
    """A schedule from ``PruneEvent``s or ``(stage, step, ratio)`` tuples."""
    parsed = []
    for event in events:
        if isinstance(event, PruneEvent):
            parsed.append(event)
        elif isinstance(event, (tuple, list)) and len(event) == 3:
            parsed.append(PruneEvent(*event))
        else:
            raise ValueError(f"event {event!r}: give a PruneEvent or a (stage, step, ratio) tuple")
    return Schedule(name, tuple(parsed), sft_steps=sft_steps, rl_steps=rl_steps)
