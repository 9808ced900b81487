"""Generated blocks in Markdown pages: replaced in place, appended when new, refused when malformed."""

from __future__ import annotations

import pytest

from bpf_train.pages import write_block


def test_a_block_is_replaced_in_place_and_the_rest_of_the_page_kept(tmp_path):
    page = tmp_path / "docs" / "topic.md"
    write_block(page, "bench:table", "| a |\n|---|\n| 1 |\n")  # a new page
    assert page.read_text() == "<!-- bench:table:begin -->\n| a |\n|---|\n| 1 |\n<!-- bench:table:end -->\n"
    page.write_text("# Topic\n\nBefore.\n\n" + page.read_text() + "\nAfter, by hand.\n")
    write_block(page, "bench:table", "| a |\n|---|\n| 2 |")
    assert page.read_text() == (
        "# Topic\n\nBefore.\n\n<!-- bench:table:begin -->\n| a |\n|---|\n| 2 |\n<!-- bench:table:end -->\n"
        "\nAfter, by hand.\n"
    )
    write_block(page, "other", "text")  # a block the page lacks goes at its end
    assert page.read_text().endswith("After, by hand.\n\n<!-- other:begin -->\ntext\n<!-- other:end -->\n")
    assert page.read_text().count("| 2 |") == 1


def test_malformed_markers_and_bad_names_are_refused_by_name(tmp_path):
    page = tmp_path / "topic.md"
    page.write_text("<!-- t:begin -->\nold\n")
    with pytest.raises(ValueError, match=r"topic.md: block 't' needs one <!-- t:begin --> followed by one"):
        write_block(page, "t", "new")
    page.write_text("<!-- t:end -->\nold\n<!-- t:begin -->\n")
    with pytest.raises(ValueError, match="found 1 and 1"):
        write_block(page, "t", "new")
    assert page.read_text() == "<!-- t:end -->\nold\n<!-- t:begin -->\n"  # untouched
    with pytest.raises(ValueError, match="block name 'a -->'"):
        write_block(page, "a -->", "new")
