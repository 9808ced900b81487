"""headroom.py's kept answers: a run's held-out answers are reused only for the same prompts and weights."""

from __future__ import annotations

import os

import headroom


def test_saved_answers_come_back_only_for_the_same_prompts_limit_and_weights(tmp_path):
    weights = tmp_path / "rl" / "final" / "model.safetensors"
    weights.parent.mkdir(parents=True)
    weights.write_bytes(b"weights")
    prompts, answers = ["first prompt", "second prompt"], [("answer one", 12), ("answer two", 30)]
    assert headroom.saved_answers(tmp_path, prompts, 192) is None
    headroom.save_answers(tmp_path, prompts, 192, answers)
    assert headroom.saved_answers(tmp_path, prompts, 192) == answers
    assert headroom.saved_answers(tmp_path, prompts[:1], 192) is None
    assert headroom.saved_answers(tmp_path, prompts, 224) is None
    os.utime(weights, ns=(0, 0))  # the model was trained again
    assert headroom.saved_answers(tmp_path, prompts, 192) is None


def test_a_row_measured_again_takes_its_kinds_place_and_the_table_keeps_its_order():
    rows = [{"kind": k, "name": k} for k in ("default", "reference", "single_answer", "oracle", "sb3", "llm")]
    again = headroom.replace_row(rows, {"kind": "sb3", "name": "sb3 again"})
    assert [r["name"] for r in again] == ["default", "reference", "single_answer", "oracle", "sb3 again", "llm"]
    without_sb3 = [r for r in rows if r["kind"] != "sb3"]
    assert headroom.replace_row(without_sb3, {"kind": "sb3", "name": "new"})[4]["name"] == "new"
