"""The answer parser: round trips, aliases, bad values with reasons, bounded work on hostile input, never eval."""

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from racellm_env import params as param_table
from racellm_env.parsing import (
    MAX_CANDIDATES,
    MAX_DEPTH,
    MAX_TOKENS,
    check_format,
    check_params,
    extraction_credit,
    format_credit,
    names_credit,
    parse_params,
    parse_verdict,
)
from racellm_env.prompts import format_answer, format_verdict

in_bounds = st.fixed_dictionaries(
    {},
    optional={p.name: st.floats(p.low, p.high, allow_nan=False) for p in param_table.PARAMETERS},
).filter(bool)


@given(in_bounds, st.text(max_size=200).filter(lambda t: "<" not in t))
def test_formatted_answers_parse_back_exactly_and_score_fully(params, reasoning):
    text = format_answer(params, reasoning)
    parsed = parse_params(text)
    assert parsed.values == params
    validity = check_params(parsed)
    assert validity.score == 1.0 and validity.applied == params and not validity.issues
    assert check_format(text) is None


literal = st.recursive(
    st.none() | st.booleans() | st.floats() | st.integers() | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=12,
)
junk = st.text(alphabet=st.sampled_from(list("{}[]()'\":,=#\\ \n-+.eE0123456789qvnan_infTrue")), max_size=300)


@settings(max_examples=300)
@given(
    st.one_of(
        st.text(max_size=500),
        junk,
        literal.map(lambda v: f"new_mpc_params = {v!r}"),
        junk.map("new_mpc_params = {".__add__),
    )
)
def test_any_text_is_parsed_without_raising_and_explains_a_failure(text):
    parsed = parse_params(text)
    validity = check_params(parsed)
    assert 0.0 <= validity.score <= 1.0
    if not parsed.found:
        assert isinstance(parsed.reason, str) and parsed.reason and validity.score == 0.0
    for name, value in validity.applied.items():
        assert param_table.BY_NAME[name].low <= value <= param_table.BY_NAME[name].high
    assert check_format(text) is None or isinstance(check_format(text), str)
    verdict, reason = parse_verdict(text)
    assert (verdict is None) == isinstance(reason, str)


@given(st.dictionaries(st.sampled_from(param_table.NAMES), literal, min_size=1, max_size=5))
def test_python_literal_dicts_keep_exactly_their_finite_numbers(entries):
    parsed = parse_params(f"new_mpc_params = {entries!r}")
    expected = {
        k: float(v)
        for k, v in entries.items()
        if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) and abs(v) < 1e300
    }
    for name, value in expected.items():
        assert parsed.values[name] == value
    assert set(parsed.values) <= set(entries)


def test_aliases_map_to_parameters_with_half_credit():
    parsed = parse_params("new_mpc_params = {'q_v': 2.0, 'weight_qn': 3, 'max_speed': 4.5, 'qalpha': 1}")
    assert parsed.values == {"qv": 2.0, "qn": 3.0, "v_max": 4.5, "qalpha": 1.0}
    validity = check_params(parsed)
    assert validity.score == pytest.approx((0.5 + 0.5 + 0.5 + 1.0) / 4)
    assert any("'q_v' is an alias of 'qv'" in issue for issue in validity.issues)


@pytest.mark.parametrize(
    "value, issue",
    [
        ("nan", "nan is not a finite number"),
        ("-inf", "-inf is not a finite number"),
        ("1e309", "1e309 is not a finite number"),
        ("'2.0'", "'2.0' is a string, not a number"),
        ("True", "True is not a number"),
        ("None", "None is not a number"),
        ("[1, 2]", "[1, 2] is a container, not a number"),
        ("{'a': {'b': 1}}", "is a container"),
        ("float('nan')", "is an expression, not a number (it is never evaluated)"),
        ("2 * 5", "2 * 5 is an expression"),
    ],
)
def test_bad_values_are_dropped_with_a_reason(value, issue):
    parsed = parse_params(f"new_mpc_params = {{'qv': {value}, 'qn': 5.0}}")
    assert parsed.values == {"qn": 5.0}
    validity = check_params(parsed)
    assert any(issue in i for i in validity.issues), validity.issues
    assert validity.score == 0.5


def test_huge_values_are_clipped_and_penalised_not_rejected():
    validity = check_params(parse_params("new_mpc_params = {'v_max': 1e308, 'qn': -3, 'qv': 5}"))
    assert validity.applied == {"v_max": 30.0, "qn": 0.0, "qv": 5.0}
    assert validity.clipped == {"v_max": (1e308, -1.0, 30.0), "qn": (-3.0, 0.0, 100.0)}
    assert validity.score == pytest.approx(1 / 3)
    assert "v_max = 1e+308 is outside [-1, 30] and was clipped" in validity.issues


def test_unknown_names_and_non_string_keys_are_dropped():
    parsed = parse_params("new_mpc_params = {'speed_limit': 3, 7: 1, qv: 2}")
    assert parsed.values == {"qv": 2.0}
    issues = check_params(parsed).issues
    assert any("unknown parameter 'speed_limit'" in i for i in issues)
    assert any("key '7' is not a string" in i for i in issues)


def test_duplicate_names_keep_the_last_value_and_lose_credit():
    validity = check_params(parse_params("new_mpc_params = {'qv': 1.0, 'q_v': 200.0}"))
    assert validity.applied == {"qv": 100.0} and validity.clipped == {"qv": (200.0, 0.0, 100.0)}
    assert "qv is given twice; the last value is used" in validity.issues
    assert validity.score == 0.5


def test_first_non_empty_dict_wins_after_empty_and_malformed_ones():
    text = (
        "new_mpc_params = {} then new_mpc_params = {'qv': 1 and "
        "new_mpc_params = {'qn': 2.0, # a comment\n} and new_mpc_params = {'qv': 9.0}"
    )
    assert parse_params(text).values == {"qn": 2.0}


def test_python_code_is_never_executed(tmp_path):
    marker = tmp_path / "pwned"
    text = (
        f"new_mpc_params = {{'qv': __import__('os').system('touch {marker}'), 'qn': open('{marker}', 'w')}}"
    )
    parsed = parse_params(text)
    assert not marker.exists()
    assert parsed.found and parsed.values == {}
    assert all("never evaluated" in e.issue for e in parsed.entries)


@pytest.mark.parametrize(
    "text, reason",
    [
        ("", "no 'new_mpc_params = {...}' dict in the answer"),
        ("new_mpc_params = {}", "is empty"),
        ("new_mpc_params = {'qv': 1", "is not closed"),
        ("new_mpc_params = {'qv: 1}", "unterminated string"),
        ("new_mpc_params = {'qv' 1}", "expected ':' after the key"),
        ("new_mpc_params = {'qv': 1 'qn': 2}", "expected ',' or '}' between entries"),
        ("new_mpc_params = {'qv': (1]}", "expected ',' or ')' between entries, got ']'"),
        ("new_mpc_params = {'qv': f(1]}", "mismatched ']'"),
        ("new_mpc_params = {'qv': " + "[" * 100, f"deeper than {MAX_DEPTH} levels"),
    ],
)
def test_failures_say_why(text, reason):
    parsed = parse_params(text)
    messages = parsed.reason or " ".join(e.issue or "" for e in parsed.entries)
    assert reason in messages


MB10 = 10_000_000


@pytest.mark.parametrize(
    "text, reason",
    [
        ("x" * MB10, "no 'new_mpc_params"),
        ("new_mpc_params = {" * (MB10 // 18), f"gave up after {MAX_CANDIDATES}"),
        ("new_mpc_params = {" + "'qv': 1, " * (MB10 // 9), f"longer than {MAX_TOKENS} tokens"),
        ("new_mpc_params = {" + "[" * MB10, f"deeper than {MAX_DEPTH}"),
        ("new_mpc_params = {'qv" + "a" * MB10, "unterminated string"),
        ("new_mpc_params = {'qv': 1" + " " * MB10, "is not closed"),
    ],
    ids=["plain", "many-starts", "many-entries", "deep", "long-string", "long-whitespace"],
)
def test_ten_megabyte_answers_end_with_a_reason(text, reason):
    parsed = parse_params(text)
    assert not parsed.found and reason in parsed.reason


def test_a_ten_megabyte_value_is_read_and_dropped():
    parsed = parse_params("new_mpc_params = {'qv': '" + "a" * MB10 + "', 'qn': 3}")
    assert parsed.values == {"qn": 3.0}
    assert len(parsed.entries[0].issue) < 200


def test_format_needs_one_reasoning_then_one_answer_block():
    good = format_answer({"qv": 1.0}, "because")
    assert check_format(good) is None
    assert check_format("  \n" + good + "\n") is None
    assert "appears 0 times" in check_format("new_mpc_params = {'qv': 1}")
    assert "appears 2 times" in check_format(good + good)
    assert "order" in check_format("<answer>a</answer><reasoning>r</reasoning>")
    assert "outside the blocks: 'Sure!'" in check_format("Sure! " + good)


def test_verdicts_last_one_counts_case_insensitive():
    assert parse_verdict(format_verdict(True, "fine")) == (True, None)
    assert parse_verdict(format_verdict(False, "no"))[0] is False
    assert parse_verdict("Adhering to Human: True ... adhering to human:  **false**")[0] is False
    assert parse_verdict("Adhering to Human: maybe")[0] is None
    assert "no 'Adhering to Human: True'" in parse_verdict("yes")[1]
    assert check_format(format_verdict(True, "r")) is None


@pytest.mark.parametrize(
    "text, credit",
    [
        (format_answer({"qv": 1.0}, "because"), 1.0),
        ("Sure! " + format_answer({"qv": 1.0}, "because"), 5 / 6),  # text outside the blocks
        ("<answer>a</answer><reasoning>r</reasoning>", 4 / 6),  # every tag once, wrong order
        ("<reasoning>r</reasoning><answer>a", 3 / 6),
        ("<reasoning>r<reasoning></reasoning>", 1 / 6),
        ("no tags at all", 0.0),
    ],
)
def test_format_credit_grades_the_tags_and_is_full_exactly_when_the_format_is(text, credit):
    assert format_credit(text) == pytest.approx(credit)
    assert (format_credit(text) == 1.0) == (check_format(text) is None)


def test_extraction_and_names_credit_grade_answers_without_a_dict():
    good = "new_mpc_params = {'qv': 1}"
    assert extraction_credit(good, parse_params(good)) == 1.0
    for broken in ("new_mpc_params = {'qv': 1", "new_mpc_params = {}"):
        assert extraction_credit(broken, parse_params(broken)) == 0.5
    assert extraction_credit("qv should be 1", parse_params("qv should be 1")) == 0.0
    assert names_credit("set 'v_max' lower") == names_credit('{"qn": 3') == 0.5
    assert names_credit("set the speed lower") == names_credit(None) == 0.0


def test_a_bare_answer_is_the_answer_block_alone():
    bare, reasoned = format_answer({"qv": 1.0}, None), format_answer({"qv": 1.0}, "because")
    assert bare == "<answer>\nnew_mpc_params = {'qv': 1.0}\n</answer>"
    assert check_format(bare, "bare") is None and format_credit(bare, "bare") == 1.0
    assert "outside the blocks: '<reasoning>\\nbecause\\n</reasoning>'" in check_format(reasoned, "bare")
    assert format_credit(reasoned, "bare") == pytest.approx(3 / 4)
    assert "<reasoning> appears 0 times" in check_format(bare)  # a reasoned answer needs its reasoning
    assert check_format(format_verdict(False, None), "bare") is None
    assert parse_params(bare).values == {"qv": 1.0} and parse_verdict(format_verdict(False, None))[0] is False
    assert check_format(reasoned, "brief") is None and "<reasoning> appears 0 times" in check_format(bare, "brief")
    with pytest.raises(ValueError, match="unknown answer style 'short'; choose one of reasoned, brief, bare"):
        check_format(bare, "short")
