"""One Markdown table writer for every report edgebc prints or writes (the terminal, summary.md, profile.md)."""
from __future__ import annotations

from typing import Callable, Iterable, Sequence


def markdown_table(
    header: Sequence[str], rows: Iterable[Sequence], *, align: str | None = None, fmt: Callable[[object], str] = str
) -> str:
    """``header`` and ``rows`` as a GitHub-flavoured Markdown table; cells go through ``fmt``.

    ``align`` has one letter per column, ``l`` or ``r`` (default: all left), e.g. ``"lrr"`` for a
    label followed by two numbers.
    """
    align = align or "l" * len(header)
    if len(align) != len(header) or set(align) - {"l", "r"}:
        raise ValueError(f"align {align!r} must have one of 'l'/'r' per column ({len(header)} columns)")
    rule = "|" + "|".join("---:" if a == "r" else "---" for a in align) + "|"
    lines = ["| " + " | ".join(header) + " |", rule]
    for r in rows:
        if len(r) != len(header):
            raise ValueError(f"a row has {len(r)} cells, the header {len(header)}")
        lines.append("| " + " | ".join(fmt(v) for v in r) + " |")
    return "\n".join(lines)
