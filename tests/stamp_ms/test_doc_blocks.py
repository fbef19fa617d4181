"""A generated block replaces the text between its markers, and a doc whose markers are missing or swapped is
reported (None) rather than failing inside the split."""

from stamp_ms.doc_blocks import fill_block

START, END = "<!-- tables -->", "<!-- end tables -->"


def test_the_text_between_the_markers_is_replaced():
    assert fill_block(f"head\n{START}\nold\n{END}\ntail\n", START, END, "new") == f"head\n{START}\nnew\n{END}\ntail\n"


def test_missing_or_swapped_markers_give_none():
    assert fill_block(f"head\n{START}\nold\n", START, END, "new") is None
    assert fill_block(f"head\nold\n{END}\n", START, END, "new") is None
    assert fill_block(f"head\n{END}\nold\n{START}\ntail\n", START, END, "new") is None  # an IndexError before


def test_an_end_marker_before_the_start_one_is_not_the_blocks_end():
    doc = f"{END} is the end marker\n{START}\nold\n{END}\ntail\n"
    assert fill_block(doc, START, END, "new") == f"{END} is the end marker\n{START}\nnew\n{END}\ntail\n"
