"""The one Markdown table writer: header, alignment rule, formatted cells, and refusals of ragged input."""
from __future__ import annotations

import pytest

from edgebc.runtime.tables import markdown_table


def test_header_rule_and_cells_with_alignment_and_format():
    out = markdown_table(("action", "frames", "share"), [("stop", 3, 0.25), ("left", 9, 0.75)], align="lrr",
                         fmt=lambda v: f"{v:.0%}" if isinstance(v, float) else str(v))
    assert out.splitlines() == [
        "| action | frames | share |",
        "|---|---:|---:|",
        "| stop | 3 | 25% |",
        "| left | 9 | 75% |",
    ]


def test_ragged_rows_and_bad_alignment_are_refused():
    with pytest.raises(ValueError, match="2 cells"):
        markdown_table(("a", "b", "c"), [(1, 2)])
    with pytest.raises(ValueError, match="one of"):
        markdown_table(("a", "b"), [], align="lx")
