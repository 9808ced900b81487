"""The MPC parameter table: the single source of truth."""

import numpy as np
import pytest

from racellm_env import params as param_table


def test_table_has_the_eleven_robotxr1_parameters_with_defaults_inside_bounds():
    assert param_table.NAMES == (
        "qv", "qn", "qalpha", "qac", "qddelta", "alat_max", "a_min", "a_max", "v_min", "v_max", "track_safety_margin",
    )  # fmt: skip
    for p in param_table.PARAMETERS:
        assert p.low <= p.default <= p.high and p.unit and p.meaning
    assert param_table.BY_NAME["v_min"].low < 0 and param_table.BY_NAME["v_max"].low < 0  # reversing is expressible


def test_validate_completes_partial_dicts_and_keeps_numbers():
    full = param_table.validate({"v_max": 3, "qn": np.float32(5.0)})
    assert full["v_max"] == 3.0 and full["qn"] == 5.0 and full["qv"] == param_table.DEFAULTS["qv"]
    assert list(param_table.as_vector(full)) == [full[name] for name in param_table.NAMES]
    with pytest.raises(ValueError, match="must be a mapping"):
        param_table.validate([("v_max", 3.0)])


def test_markdown_table_lists_every_parameter_once():
    table = param_table.markdown_table()
    for p in param_table.PARAMETERS:
        assert table.count(f"| {p.name} |") == 1
    assert "[-2, 4]" in table
