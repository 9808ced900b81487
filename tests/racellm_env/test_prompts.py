"""Prompts come from the single sources (parameter table, formulation, history columns, behaviour rules)."""

import numpy as np
import pytest

from racellm_env import params as param_table
from racellm_env.behaviors import BEHAVIORS
from racellm_env.envs.history import COLUMNS, JUDGED, history_error
from racellm_env.parsing import check_format, parse_params, parse_verdict
from racellm_env.prompts import (
    CHARSET,
    PROMPT_STYLES,
    check_summary_commands,
    decision_prompt,
    explain_decision,
    format_answer,
    format_params,
    format_verdict,
    formulation_text,
    history_table,
    mpc_prompt,
    rule_decision,
    rule_value,
    rule_values,
    state_series,
)

HISTORY = np.arange(4 * len(COLUMNS), dtype=float).reshape(4, len(COLUMNS)) / 7 - 2


def test_mpc_prompt_holds_command_history_parameter_table_formulation_and_answer_format():
    current = {"qv": 3.25, "v_max": 4.0}
    prompt = mpc_prompt("Drive smoothly", HISTORY, 2.0, current)
    assert "## Human command\nDrive smoothly" in prompt
    assert param_table.markdown_table() in prompt
    for p in param_table.PARAMETERS:
        assert f"| {p.name} | {p.default:g} | [{p.low:g}, {p.high:g}] | {p.unit} | {p.meaning} |" in prompt
    assert formulation_text() in prompt and "qn n^2 + qalpha alpha^2" in prompt
    assert format_params(param_table.validate(current), "current_mpc_params") in prompt
    assert "last 2 s in 4 samples" in prompt
    for column in COLUMNS:
        assert f"{column.name} [{column.unit}]" in prompt and column.meaning in prompt
    assert f"| {HISTORY[0, 0]:.2f} | {HISTORY[0, 1]:.2f} | {HISTORY[0, 2]:.3f} |" in prompt
    assert "<reasoning>" in prompt and "new_mpc_params = {'name': value, ...}" in prompt
    assert set(prompt) <= CHARSET
    assert "``" not in prompt and ":data:" not in prompt


def test_the_format_example_in_the_prompt_is_not_mistaken_for_an_answer():
    assert not parse_params(mpc_prompt("Drive smoothly", HISTORY, 2.0)).found


def test_decision_module_output_is_passed_on():
    verdict = format_verdict(False, "too fast")
    assert f"## Decision module's assessment\n{verdict}" in mpc_prompt(
        "Go slower", HISTORY, 1.0, decision=verdict
    )


def test_decision_prompt_states_every_behaviour_rule_with_its_tolerance():
    prompt = decision_prompt("Reverse the vehicle", HISTORY, 2.0)
    for b in BEHAVIORS.values():
        assert (
            f"root mean square of {b.residual} over the samples is at most {b.tolerance:g} {b.unit}" in prompt
        )
    assert "Adhering to Human: True or False" in prompt
    assert set(prompt) <= CHARSET


def test_answers_written_by_the_templates_are_read_back():
    params = {"v_max": 3.5, "qv": 0.1 + 0.2, "track_safety_margin": 1e-7}
    answer = format_answer(params, "  pin the speed  ")
    assert answer.startswith("<reasoning>\npin the speed\n</reasoning>\n<answer>\nnew_mpc_params = {'qv': ")
    assert parse_params(answer).values == params and check_format(answer) is None
    assert list(parse_params(answer).values) == ["qv", "v_max", "track_safety_margin"]
    for verdict in (True, False):
        text = format_verdict(verdict, "r")
        assert text.endswith(f"<answer>\nAdhering to Human: {verdict}\n</answer>")
        assert parse_verdict(text) == (verdict, None) and check_format(text) is None


@pytest.mark.parametrize("error, adheres", [(0.1, True), (0.3, True), (0.31, False)])
def test_explanations_and_rule_decisions_agree_with_the_tolerance(error, adheres):
    text = explain_decision("refvel", error, 3.5)
    assert "v - 3.5" in text and f"{error:.3f} m/s" in text
    assert (
        text.endswith("adheres to the command.")
        if adheres
        else text.endswith("does not adhere to the command.")
    )
    decision = rule_decision("refvel", error, 3.5)
    assert decision == format_verdict(adheres, text) and check_format(decision) is None
    assert parse_verdict(decision) == (adheres, None)
    assert BEHAVIORS["refvel"].adheres(error) is adheres


@pytest.mark.parametrize(
    "error, printed", [(0.412, "0.412"), (0.3, "0.300"), (0.3004, "0.300400"), (0.2996, "0.299600")]
)
def test_a_value_that_would_print_as_its_tolerance_gets_more_digits(error, printed):
    assert rule_value(error, 0.3) == printed
    relation = "<=" if error <= 0.3 else ">"
    for prompt_style in ("cacheable", "summary"):
        working = rule_decision("refvel", error, 3.5, "brief", prompt_style)
        assert f"{printed} m/s {relation} 0.3 m/s" in working, "the verdict can be read from the text"
    assert f"is {printed} m/s" in explain_decision("refvel", error, 3.5)


@pytest.mark.parametrize(
    "behaviors, target_speeds, message",
    [
        (("centerline", "centerline+refvel"), "grid", r"not those of composed behaviours \(centerline\+refvel\)"),
        (("refvel",), "relative", "does not show the current speed a relative command changes"),
    ],
)
def test_summary_prompts_refuse_commands_they_cannot_show(behaviors, target_speeds, message):
    with pytest.raises(ValueError, match=message):
        check_summary_commands("summary", behaviors, target_speeds)
    check_summary_commands("cacheable", behaviors, target_speeds)


def test_history_of_the_wrong_shape_is_refused():
    with pytest.raises(ValueError, match=r"shape \(samples, 9\), got \(4, 3\)"):
        history_table(np.zeros((4, 3)), 1.0)


def test_minimal_prompts_carry_command_judged_state_names_and_answer_format():
    prompt = mpc_prompt("Drive smoothly", HISTORY, 2.0, {"v_max": 3.5}, style="minimal")
    assert "\nCommand: Drive smoothly\n" in prompt and state_series(HISTORY, 2.0) in prompt
    for name in JUDGED:
        column = COLUMNS[[c.name for c in COLUMNS].index(name)]
        values = ", ".join(
            f"{v:.{column.digits}f}" for v in HISTORY[:, [c.name for c in COLUMNS].index(name)]
        )
        assert f"{name} {values} {column.unit}" in prompt
    assert (
        "Parameters: " + ", ".join(param_table.NAMES) in prompt
        and "changed from their defaults: v_max=3.5" in prompt
    )
    assert "new_mpc_params = {'name': value, ...}" in prompt and not parse_params(prompt).found
    assert "changed from their defaults: none" in mpc_prompt("Go", HISTORY, 2.0, style="minimal")
    verdict = format_verdict(True, "on\nthe line")
    assert "Decision module: <reasoning> on the line" in mpc_prompt(
        "Go", HISTORY, 2.0, decision=verdict, style="minimal"
    )
    assert set(prompt) <= CHARSET


def test_minimal_decision_prompt_states_every_rule_on_the_columns_it_shows():
    prompt = decision_prompt("Reverse the vehicle", HISTORY, 2.0, style="minimal")
    assert state_series(HISTORY, 2.0) in prompt and "Adhering to Human: True or False" in prompt
    for b in BEHAVIORS.values():
        assert f"{b.name}: {b.residual} <= {b.tolerance:g} {b.unit}" in prompt


@pytest.mark.parametrize("answer_style", ["reasoned", "bare"])
def test_cacheable_prompts_are_minimal_ones_with_the_shared_lines_first(answer_style):
    verdict = format_verdict(False, None)
    for build in (
        lambda command, history, current, style: mpc_prompt(
            command, history, 2.0, current, verdict, style, answer_style=answer_style
        ),
        lambda command, history, current, style: decision_prompt(
            command, history, 2.0, style, answer_style=answer_style
        ),
    ):
        minimal = build("Drive smoothly", HISTORY, {"v_max": 3.5}, "minimal")
        cacheable = build("Drive smoothly", HISTORY, {"v_max": 3.5}, "cacheable")
        split = minimal.replace("; changed from their defaults: ", "\nChanged from their defaults: ")
        assert sorted(cacheable.splitlines()) == sorted(split.splitlines()), "the same lines, reordered"
        other = build("Reverse the vehicle", HISTORY + 1, {"qv": 2.0}, "cacheable")
        lines, others = cacheable.splitlines(), other.splitlines()
        shared = next(i for i, (a, b) in enumerate(zip(lines, others, strict=True)) if a != b)
        assert shared >= 4 and lines[shared - 1] == "</answer>" and lines[shared].startswith("Command: ")


def test_summary_prompts_are_cacheable_ones_with_each_rules_value_in_place_of_the_series():
    verdict = format_verdict(True, None)
    for speed in (None, 3.5):
        for build in (
            lambda style, speed=speed: mpc_prompt("Go", HISTORY, 2.0, {"qv": 2.0}, verdict, style, target_speed=speed),
            lambda style, speed=speed: decision_prompt("Go", HISTORY, 2.0, style, target_speed=speed),
        ):
            summary, cacheable = build("summary"), build("cacheable")
            values = rule_values(HISTORY, 2.0, speed)
            assert summary == cacheable.replace(state_series(HISTORY, 2.0), values)
            assert len(summary) < len(cacheable)
    line = rule_values(HISTORY, 2.0, 3.5)
    assert line.startswith("Last 2 s, root mean squares: centerline ")
    for b in BEHAVIORS.values():
        value = history_error(HISTORY, b.name, 3.5)
        assert f"{b.name} {value:.3f} {b.unit}" in line, "the value the verdict compares with the tolerance"
    assert "refvel" not in rule_values(HISTORY, 2.0), "no commanded speed, no refvel value"


@pytest.mark.parametrize("style", ["full", "compact", "minimal"])
def test_styles_are_ordered_by_length(style):
    lengths = [
        len(mpc_prompt("Drive smoothly", HISTORY, 2.0, style=s)) for s in ("full", "compact", "minimal")
    ]
    assert lengths == sorted(lengths, reverse=True)
    assert "Drive smoothly" in decision_prompt("Drive smoothly", HISTORY, 2.0, style=style)


def test_unknown_prompt_styles_are_refused():
    with pytest.raises(
        ValueError, match=r"unknown prompt style 'tiny'; choose one of full, compact, minimal, cacheable, summary$"
    ):
        mpc_prompt("Go", HISTORY, 2.0, style="tiny")


@pytest.mark.parametrize("style", PROMPT_STYLES)
def test_bare_prompts_ask_for_the_answer_block_alone(style):
    for prompt, placeholder in (
        (
            mpc_prompt("Go", HISTORY, 2.0, style=style, answer_style="bare"),
            "new_mpc_params = {'name': value, ...}",
        ),
        (decision_prompt("Go", HISTORY, 2.0, style, answer_style="bare"), "Adhering to Human: True or False"),
    ):
        assert f"<answer>\n{placeholder}\n</answer>" in prompt
        assert "<reasoning>" not in prompt and "Think about" not in prompt
    assert "<reasoning>\nyour reasoning\n</reasoning>" in mpc_prompt("Go", HISTORY, 2.0, style=style)
    with pytest.raises(ValueError, match="unknown answer style 'terse'"):
        decision_prompt("Go", HISTORY, 2.0, style, answer_style="terse")


def test_a_bare_rule_decision_is_the_verdict_alone():
    decision = rule_decision("refvel", 0.5, 3.5, answer_style="bare")
    assert decision == "<answer>\nAdhering to Human: False\n</answer>"
    assert check_format(decision, "bare") is None and parse_verdict(decision) == (False, None)
