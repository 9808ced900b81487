"""Latency of the decision -> MPC cascade on llama.cpp: tokens generated and seconds per stage.

A smaller model is not faster end to end if it writes more: pruning the decision module changes the text the
MPC module receives, and pruning the MPC module can make it more verbose (the paper's Fig. 6). So each stage
reports its generated tokens next to its seconds.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from bpf_train.deploy.prompts import Prompt
from bpf_train.deploy.runner import Completion, LlamaCppRunner

if TYPE_CHECKING:
    from bpf_train.config import RunConfig


@dataclass(frozen=True)
class CascadeCase:
    """One scenario: the decision prompt, and how the MPC prompt is built from the decision's text."""

    name: str
    decision_prompt: Prompt
    build_mpc_prompt: Callable[[str], Prompt]


def evaluation_cases(
    mpc_config: RunConfig, decision_config: RunConfig | None = None, count: int | None = None
) -> list[CascadeCase]:
    """The cascade cases of an MPC run's held-out evaluation, as the study times them: the first episode of
    each evaluation command (the first ``count`` of them), the decision prompt in the styles of
    ``decision_config`` (see :func:`bpf_train.evaluate.evaluation_prompts`)."""
    from bpf_train.evaluate import evaluation_prompts

    episodes = evaluation_prompts(mpc_config, decision_config)[:: mpc_config.eval_episodes][:count]
    return [CascadeCase(p.command, p.decision, p.with_decision) for p in episodes]


@dataclass(frozen=True)
class CascadeResult:
    case: str
    decision: Completion
    mpc: Completion

    @property
    def seconds(self) -> float:
        return self.decision.seconds + self.mpc.seconds


@dataclass(frozen=True)
class CascadePair:
    """A decision runner and an MPC runner, the cases they answer, and whether both stages keep llama.cpp's KV
    cache of the prefix each prompt shares with its runner's previous call (see :meth:`LlamaCppRunner.chat`)."""

    decision: LlamaCppRunner
    mpc: LlamaCppRunner
    cases: Sequence[CascadeCase]
    reuse_prefix: bool = False


def run_cascade(
    decision: LlamaCppRunner,
    mpc: LlamaCppRunner,
    cases: Sequence[CascadeCase],
    *,
    decision_max_tokens: int = 256,
    mpc_max_tokens: int = 256,
    reuse_prefix: bool = False,
) -> list[CascadeResult]:
    """Run every case: the decision model answers its prompt, then the MPC model answers the prompt built
    from that answer; greedy decoding, each stage from a cold KV cache, or with ``reuse_prefix`` from the KV
    cache of the prefix its prompt shares with its runner's previous call (llama.cpp's prompt cache: the
    instructions and parameter table every command repeats)."""
    (results,) = run_cascades(
        {"": CascadePair(decision, mpc, cases, reuse_prefix)},
        decision_max_tokens=decision_max_tokens, mpc_max_tokens=mpc_max_tokens,
    ).values()  # fmt: skip
    return results


def run_cascades(
    pairs: Mapping[str, CascadePair], *, decision_max_tokens: int = 256, mpc_max_tokens: int = 256
) -> dict[str, list[CascadeResult]]:
    """Run every named pair's cases side by side, as :func:`run_cascade` does for one: case by case (the
    pairs' ``i``-th cases in turn, so every pair needs as many), each pair in turn, the order rotated by one
    pair per case, so that a slow spell of a shared machine falls on every pair alike (separate runs of one
    model on such a machine can differ by 10-20%, as much as a 10% prune saves). A runner may serve several
    pairs; a pair that reuses prompt prefixes then reuses whatever its runners' previous call left, so give it
    runners of its own to time what it alone would do. Returns each pair's results in case order."""
    names = list(pairs)
    counts = {name: len(pairs[name].cases) for name in names}
    if len(set(counts.values())) > 1:
        raise ValueError(f"cascade pairs side by side need as many cases each; got {counts}")
    results: dict[str, list[CascadeResult]] = {name: [] for name in names}
    for index in range(next(iter(counts.values()), 0)):
        shift = index % len(names)
        for name in names[shift:] + names[:shift]:
            pair = pairs[name]
            case = pair.cases[index]
            first = pair.decision.chat(
                case.decision_prompt, decision_max_tokens, reuse_prefix=pair.reuse_prefix
            )
            second = pair.mpc.chat(
                case.build_mpc_prompt(first.text), mpc_max_tokens, reuse_prefix=pair.reuse_prefix
            )
            results[name].append(CascadeResult(case=case.name, decision=first, mpc=second))
    return results


def cascade_rows(results: Sequence[CascadeResult]) -> tuple[dict[str, float], list[dict]]:
    """The mean of every number over the cases, and per case a flat row: the case, the total seconds and, per
    stage, the prompt, reused and generated tokens, the seconds and the text."""
    rows = []
    for result in results:
        row = {"case": result.case, "seconds": result.seconds}
        for stage in ("decision", "mpc"):
            c = getattr(result, stage)
            row |= {f"{stage}_prompt_tokens": c.prompt_tokens, f"{stage}_reused_tokens": c.reused_tokens,
                    f"{stage}_tokens": c.generated_tokens, f"{stage}_seconds": c.seconds,
                    f"{stage}_text": c.text}  # fmt: skip
        rows.append(row)
    numbers = [key for key in (rows[0] if rows else {}) if key != "case" and not key.endswith("_text")]
    return {key: sum(row[key] for row in rows) / len(rows) for key in numbers}, rows


def format_cascade_table(results: list[CascadeResult]) -> str:
    """A Markdown table: per case and stage, prompt tokens, generated tokens and seconds; the total."""
    lines = [
        "| case | decision prompt | decision tokens | decision s | MPC prompt | MPC tokens | MPC s | total s |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in results:
        d, m = r.decision, r.mpc
        lines.append(
            f"| {r.case} | {d.prompt_tokens} | {d.generated_tokens} | {d.seconds:.2f} | {m.prompt_tokens} "
            f"| {m.generated_tokens} | {m.seconds:.2f} | {r.seconds:.2f} |"
        )
    return "\n".join(lines)
