"""The prompts the two LLM modules read and the answers they write: the single source of both.

The envs build their observations with :func:`mpc_prompt` and :func:`decision_prompt`; supervised
fine-tuning builds its target responses with :func:`format_answer` and :func:`format_verdict`, so a
trained model writes exactly what :mod:`racellm_env.parsing` reads. An MPC answer looks like::

    <reasoning>
    The command asks for 3.5 m/s, so both speed bounds go to 3.5 m/s.
    </reasoning>
    <answer>
    new_mpc_params = {'v_min': 3.5, 'v_max': 3.5}
    </answer>

and a decision answer ends in ``Adhering to Human: True`` or ``Adhering to Human: False`` inside the
answer block. Answers come in three :data:`ANSWER_STYLES`: ``reasoned`` (RobotxR1's, as above), ``brief``
(the reasoning block holds only the working in one line, ``refvel: rms(v - 3.5) = 0.412 m/s > 0.3 m/s``, so
that the verdict still follows from a written computation) and ``bare`` (the answer block alone: a deployed
module decodes only what is acted on). Every prompt uses only
:data:`CHARSET` (printable ASCII and newlines).

Prompts come in five :data:`PROMPT_STYLES`: ``full`` (RobotxR1's content: the state history as a table
with a legend, the parameter table with meanings, the MPC formulation), ``compact`` (the same without the
formulation, the legend and the meanings), ``minimal`` (for small models on CPUs, where every prompt
token is paid in every SFT and GRPO step: the command, the state columns every behaviour is judged on as
one line, the parameters' names and those that differ from their defaults, and the answer format) and
``cacheable`` (``minimal``'s lines with those every prompt shares first, the role, the parameter names or
rules and the answer format, and the command, state, changed parameters and decision last: a deployed
module's prompt cache, llama.cpp's, then serves the shared part from the previous call) and ``summary``
(``cacheable``'s lines with the state series replaced by each adherence rule's value over the samples, as the
verdict is computed: the module reads the command and compares a value with its tolerance instead of
computing a root mean square, and the prompt is the shortest).
``python benchmarks/prompt_tokens.py`` prints their token counts.
"""

from __future__ import annotations

import re
import string
from collections.abc import Iterable, Mapping

import numpy as np

from racellm_env import behaviors
from racellm_env import params as param_table
from racellm_env.envs.history import COLUMNS, JUDGED, NAMES, history_error
from racellm_env.mpc import formulation

REASONING = ("<reasoning>", "</reasoning>")
ANSWER = ("<answer>", "</answer>")
PARAMS_NAME = "new_mpc_params"
VERDICT = "Adhering to Human"
PROMPT_STYLES = ("full", "compact", "minimal", "cacheable", "summary")
"""Prompt variants, longest first (see the module docstring)."""
ANSWER_STYLES = ("reasoned", "brief", "bare")
"""Answer variants: a reasoning block then the answer block, the same with one line of working, or the answer
block alone."""
_REASONING_PLACEHOLDER = {"reasoned": "your reasoning", "brief": "your working, in one line", "bare": None}
"""The reasoning block a prompt's answer format shows, by answer style (None: no block)."""
CHARSET = frozenset(string.printable) - frozenset("\r\x0b\x0c\t")
"""Characters a prompt may contain (and the text spaces' charset)."""

_MPC_ROLE = (
    "You are the MPC module of a 1:10 scale autonomous race car. A model predictive controller (MPC) "
    "drives the car along a racing line; you change its parameters so that the car does what the "
    "human asks."
)
_DECISION_ROLE = (
    "You are the decision module of a 1:10 scale autonomous race car. You read a human's command and "
    "the car's recent state, and decide whether the car currently does what the human asked."
)
_MINIMAL_MPC_ROLE = "You tune the MPC of a 1:10 race car so that the car does what the driver asks."
_MINIMAL_DECISION_ROLE = "You judge whether a 1:10 race car does what the driver asks."


def formulation_text() -> str:
    """The MPC formulation (:mod:`racellm_env.mpc.formulation`'s docstring) without reStructuredText markup."""
    text = re.sub(r":\w+:`~?([^`]*)`", r"\1", formulation.__doc__.strip())
    return text.replace("``", "`").replace("::\n", ":\n")


def format_params(params: Mapping[str, float], name: str = PARAMS_NAME) -> str:
    """``new_mpc_params = {'qv': 2.0, ...}``: exact floats (``repr``), in :data:`racellm_env.params.NAMES` order."""
    order = sorted(params, key=lambda k: param_table.NAMES.index(k) if k in param_table.NAMES else len(param_table.NAMES))
    return f"{name} = {{{', '.join(f'{key!r}: {float(params[key])!r}' for key in order)}}}"


def format_answer(params: Mapping[str, float], reasoning: str | None) -> str:
    """An MPC answer: the reasoning block (none for a ``bare`` answer: ``reasoning=None``), then the answer
    block with the parameter changes."""
    return _blocks(reasoning, format_params(params))


def format_verdict(adhering: bool, reasoning: str | None) -> str:
    """A decision answer: the reasoning block (none when ``reasoning`` is None), then
    ``Adhering to Human: True|False`` in the answer block."""
    return _blocks(reasoning, f"{VERDICT}: {bool(adhering)}")


def answer_block(text: str) -> str | None:
    """The first answer block of ``text`` with its tags (the verdict of a decision answer without the working
    before it), or None when it has no complete one."""
    start = text.find(ANSWER[0])
    end = text.find(ANSWER[1], start)
    return None if start < 0 or end < 0 else text[start : end + len(ANSWER[1])]


def _blocks(reasoning: str | None, answer: str) -> str:
    block = f"{ANSWER[0]}\n{answer}\n{ANSWER[1]}"
    return block if reasoning is None else f"{REASONING[0]}\n{reasoning.strip()}\n{REASONING[1]}\n{block}"


def answer_tags(answer_style: str = "reasoned") -> tuple[str, ...]:
    """The tags an answer of ``answer_style`` (:data:`ANSWER_STYLES`) holds once each, in order."""
    return ANSWER if check_answer_style(answer_style) == "bare" else (*REASONING, *ANSWER)


def check_answer_style(answer_style: str) -> str:
    """``answer_style`` if it is one of :data:`ANSWER_STYLES`, else a ``ValueError`` listing them."""
    if answer_style not in ANSWER_STYLES:
        raise ValueError(f"unknown answer style {answer_style!r}; choose one of {', '.join(ANSWER_STYLES)}")
    return answer_style


def _answer_format(answer: str, answer_style: str) -> str:
    """The answer format a prompt shows: ``answer`` as a placeholder, after the answer style's reasoning block."""
    return _blocks(_REASONING_PLACEHOLDER[check_answer_style(answer_style)], answer)


def check_style(style: str) -> str:
    """``style`` if it is one of :data:`PROMPT_STYLES`, else a ``ValueError`` listing them."""
    if style not in PROMPT_STYLES:
        raise ValueError(f"unknown prompt style {style!r}; choose one of {', '.join(PROMPT_STYLES)}")
    return style


def check_summary_commands(style: str, behavior_names: Iterable[str], target_speeds: str) -> None:
    """A ``ValueError`` when a ``summary`` prompt (:func:`rule_values`) could not tell the answer: it shows the
    four base rules' values, not a composed behaviour's, nor the current speed a relative command changes."""
    if style != "summary":
        return
    composed = [name for name in behavior_names if name in behaviors.COMPOSED]
    if composed:
        raise ValueError(
            f"prompt_style='summary' shows the four base rules' values, not those of composed behaviours "
            f"({', '.join(composed)}): use 'minimal' or 'cacheable' for them"
        )
    if target_speeds == "relative":
        raise ValueError(
            "prompt_style='summary' does not show the current speed a relative command changes "
            "(target_speeds='relative'): use 'minimal' or 'cacheable'"
        )


def history_table(history: np.ndarray, seconds: float, legend: bool = True) -> str:
    """The state history as a Markdown table with (unless ``legend`` is False) a legend of its columns
    (see :mod:`racellm_env.envs.history`)."""
    history = _checked(history)
    header = "| " + " | ".join(f"{c.name} [{c.unit}]" for c in COLUMNS) + " |"
    rows = [header, "|" + "---|" * len(COLUMNS)]
    for row in history:
        cells = (f"{value:.{c.digits}f}" for value, c in zip(row, COLUMNS, strict=True))
        rows.append("| " + " | ".join(cells) + " |")
    text = f"The last {seconds:g} s in {len(history)} samples, oldest first:\n" + "\n".join(rows)
    if legend:
        text += "\n" + "\n".join(f"- {c.name} [{c.unit}]: {c.meaning}" for c in COLUMNS)
    return text


def state_series(history: np.ndarray, seconds: float) -> str:
    """The state history as one line of the columns every behaviour is judged on
    (:data:`racellm_env.envs.history.JUDGED`), oldest first, for the ``minimal`` prompts."""
    columns = dict(zip(NAMES, _checked(history).T, strict=True))
    parts = (
        f"{c.name} {', '.join(f'{v:.{c.digits}f}' for v in columns[c.name])} {c.unit}"
        for c in COLUMNS
        if c.name in JUDGED
    )
    return f"Last {seconds:g} s, oldest first: " + "; ".join(parts)


def rule_value(error: float, tolerance: float) -> str:
    """A rule's value as the prompts and decision answers print it: three decimals, or six where three would
    print the tolerance itself (a verdict that then reads ``0.300 > 0.3`` could not be told from the text)."""
    text = f"{error:.3f}"
    return f"{error:.6f}" if float(text) == tolerance and error != tolerance else text


def rule_values(history: np.ndarray, seconds: float, target_speed: float | None = None) -> str:
    """Each adherence rule's value over the state history, the root mean square its verdict compares with the
    tolerance, in one line for the ``summary`` prompts: ``Last 2 s, root mean squares: centerline 0.061 m;
    ...``. A rule that needs the commanded speed V (``refvel``) is left out when ``target_speed`` is None."""
    history = _checked(history)
    parts = (
        f"{b.name} {rule_value(history_error(history, b.name, target_speed), b.tolerance)} {b.unit}"
        for b in behaviors.BEHAVIORS.values()
        if target_speed is not None or not behaviors.needs_speed(b.name)
    )
    return f"Last {seconds:g} s, root mean squares: " + "; ".join(parts)


def _situation(
    command: str, conditions: str | None, history: np.ndarray, seconds: float, style: str, target_speed: float | None
) -> list[str]:
    """The lines of a ``minimal``, ``cacheable`` or ``summary`` prompt that change from call to call: the
    command, the conditions (informed envs) and the judged state series (``summary``: the rules' values)."""
    state = rule_values(history, seconds, target_speed) if style == "summary" else state_series(history, seconds)
    return [f"Command: {command}", *([f"Conditions: {conditions}"] if conditions is not None else []), state]


def _checked(history: np.ndarray) -> np.ndarray:
    history = np.asarray(history, dtype=float)
    if history.ndim != 2 or history.shape[1] != len(COLUMNS):
        raise ValueError(f"a state history has shape (samples, {len(COLUMNS)}), got {history.shape}")
    return history


def mpc_prompt(
    command: str,
    history: np.ndarray,
    seconds: float,
    current: Mapping[str, float] | None = None,
    decision: str | None = None,
    style: str = "full",
    conditions: str | None = None,
    answer_style: str = "reasoned",
    target_speed: float | None = None,
) -> str:
    """The MPC module's prompt in ``style`` (:data:`PROMPT_STYLES`): command, state history, current
    parameters, parameter table, MPC formulation and answer format (of ``answer_style``,
    :data:`ANSWER_STYLES`), less of them in the shorter styles. ``decision`` is the decision module's answer,
    when there is one; ``conditions`` the episode's conditions in words, for an informed env
    (:func:`racellm_env.conditions.describe`); ``target_speed`` the commanded speed, which a ``summary``
    prompt's ``refvel`` value needs (:func:`rule_values`)."""
    check_style(style)
    current = param_table.validate(current or {})
    answer_format = _answer_format(f"{PARAMS_NAME} = {{'name': value, ...}}", answer_style)
    think = {
        "reasoned": "Think about the command and the car's state, then answer",
        "brief": "Write the behaviour the command asks for in one line, then answer",
        "bare": "Answer",
    }[answer_style]
    if style in ("minimal", "cacheable", "summary"):
        changed = ", ".join(f"{k}={v:g}" for k, v in current.items() if v != param_table.DEFAULTS[k]) or "none"
        situation = _situation(command, conditions, history, seconds, style, target_speed)
        situation += [f"Decision module: {' '.join(decision.split())}"] if decision is not None else []
        instructions = ["Answer in this format, listing only the parameters you change:", answer_format]
        if style != "minimal":
            names = f"Parameters: {', '.join(param_table.NAMES)}"
            lines = [names, *instructions, *situation, f"Changed from their defaults: {changed}"]
        else:
            names = f"Parameters: {', '.join(param_table.NAMES)}; changed from their defaults: {changed}"
            lines = [*situation, names, *instructions]
        return "\n".join([_MINIMAL_MPC_ROLE, *lines])
    compact = style == "compact"
    sections = [
        _MPC_ROLE,
        f"## Human command\n{command}",
        *([f"## Conditions\n{conditions}"] if conditions is not None else []),
        f"## Robot state history\n{history_table(history, seconds, legend=not compact)}",
    ]
    if decision is not None:
        sections.append(f"## Decision module's assessment\n{decision.strip()}")
    sections += [
        f"## Current MPC parameters\n{format_params(current, 'current_mpc_params')}",
        f"## MPC parameters you may change\n{param_table.markdown_table(meanings=not compact)}",
        *([] if compact else [f"## MPC formulation\n{formulation_text()}"]),
        f"## Answer format\n{think} in exactly this format:\n"
        + answer_format
        + "\nList only the parameters you change, by the names in the table above; the others keep their "
        "current values. Values outside a parameter's range are clipped to it.",
    ]
    return "\n\n".join(sections)


def adherence_rules() -> str:
    """The rule behind each verdict: a behaviour's error over the state history and its tolerance."""
    lines = []
    for b in behaviors.BEHAVIORS.values():
        lines.append(
            f"- {b.name} ({b.description}): the root mean square of {b.residual} over the samples "
            f"is at most {b.tolerance:g} {b.unit}"
        )
    return (
        "A car adheres to a command when, over the samples shown, it meets the rule of the behaviour the "
        "command asks for (V is the commanded speed):\n" + "\n".join(lines)
    )


def decision_prompt(
    command: str,
    history: np.ndarray,
    seconds: float,
    style: str = "full",
    conditions: str | None = None,
    answer_style: str = "reasoned",
    target_speed: float | None = None,
) -> str:
    """The decision module's prompt in ``style`` (:data:`PROMPT_STYLES`): command, state history, the
    adherence rules and the answer format (``compact`` leaves out the history's column legend,
    ``minimal`` shows the history as the judged series and the rules in one line, ``cacheable`` the
    same with the rules and answer format first, ``summary`` as ``cacheable`` with the rules' values in place
    of the series); ``conditions``, ``answer_style`` and ``target_speed`` as in :func:`mpc_prompt`."""
    check_style(style)
    answer_format = _answer_format(f"{VERDICT}: True or False", answer_style)
    think = {
        "reasoned": "Think about which behaviour the command asks for and whether the car meets its rule, then answer",
        "brief": "Write the behaviour's rule with the value over the samples in one line, then answer",
        "bare": "Answer",
    }[answer_style]
    if style in ("minimal", "cacheable", "summary"):
        rules = "; ".join(
            f"{b.name}: {b.residual} <= {b.tolerance:g} {b.unit}" for b in behaviors.BEHAVIORS.values()
        )
        situation = _situation(command, conditions, history, seconds, style, target_speed)
        shared = [
            f"Rules (root mean square over the samples; V is the commanded speed): {rules}",
            "Answer in this format:",
            answer_format,
        ]
        lines = [*situation, *shared] if style == "minimal" else [*shared, *situation]
        return "\n".join([_MINIMAL_DECISION_ROLE, *lines])
    return "\n\n".join(
        [
            _DECISION_ROLE,
            f"## Human command\n{command}",
            *([f"## Conditions\n{conditions}"] if conditions is not None else []),
            f"## Robot state history\n{history_table(history, seconds, legend=style == 'full')}",
            f"## Rules\n{adherence_rules()}",
            f"## Answer format\n{think} in exactly this format:\n" + answer_format,
        ]
    )


def rule_decision(
    behavior: str,
    error: float,
    target_speed: float | None = None,
    answer_style: str = "reasoned",
    prompt_style: str = "full",
) -> str:
    """The decision answer of the adherence rule (the decision module's supervised target): the verdict
    :meth:`~racellm_env.behaviors.Behavior.adheres`, after :func:`explain_decision`'s reasoning (``reasoned``),
    :func:`brief_decision`'s working for a prompt of ``prompt_style`` (``brief``) or none (``bare``)."""
    adhering = behaviors.check_behavior(behavior).adheres(error)
    style = check_answer_style(answer_style)
    if style == "bare":
        return format_verdict(adhering, None)
    if style == "brief":
        return format_verdict(adhering, brief_decision(behavior, error, target_speed, prompt_style))
    return format_verdict(adhering, explain_decision(behavior, error, target_speed))


def brief_decision(
    behavior: str, error: float, target_speed: float | None = None, prompt_style: str = "full"
) -> str:
    """A decision verdict's working in one line (the ``brief`` answer style):
    ``refvel: rms(v - 3.5) = 0.412 m/s > 0.3 m/s``; under a ``summary`` prompt, which shows each rule's value
    by name (:func:`rule_values`), the value and the comparison alone: ``refvel: 0.412 m/s > 0.3 m/s``."""
    b = behaviors.check_behavior(behavior)
    relation = "<=" if b.adheres(error) else ">"
    comparison = f"{rule_value(error, b.tolerance)} {b.unit} {relation} {b.tolerance:g} {b.unit}"
    if check_style(prompt_style) == "summary":
        return f"{b.name}: {comparison}"
    residual = b.residual.replace("V", f"{target_speed:g}") if behaviors.needs_speed(behavior) else b.residual
    return f"{b.name}: rms({residual}) = {comparison}"


def explain_decision(behavior: str, error: float, target_speed: float | None = None) -> str:
    """A short, true reasoning for a decision verdict (for supervised targets): the rule and the error."""
    b = behaviors.check_behavior(behavior)
    speed = behaviors.needs_speed(behavior)
    residual = b.residual.replace("V", f"{target_speed:g}") if speed else b.residual
    adhering = b.adheres(error)
    return (
        f"The command asks the car to {b.description}"
        + (f" ({target_speed:g} m/s)" if speed else "")
        + f". The root mean square of {residual} over the samples is {rule_value(error, b.tolerance)} {b.unit}, "
        + ("within" if adhering else "above")
        + f" the tolerance of {b.tolerance:g} {b.unit}, so the car "
        + ("adheres to the command." if adhering else "does not adhere to the command.")
    )
