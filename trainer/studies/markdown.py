"""Markdown tables for the studies' reports (screen.md, ablation.md, selection.md, ...): one builder, so a row
can never carry more or fewer cells than its header and slide its numbers under the wrong headings."""
from __future__ import annotations

from collections.abc import Iterable, Sequence


def row(cells: Sequence[object]) -> str:
    return "| " + " | ".join(str(c) for c in cells) + " |"


def table(header: Sequence[str], rows: Iterable[Sequence[object]]) -> list[str]:
    """The lines of a markdown table: the header, its rule, one line per row. A row whose length is not the header's
    is a bug in the study that wrote it, raised here rather than read later as a shifted column."""
    lines = [row(header), "|---" * len(header) + "|"]
    for cells in rows:
        if len(cells) != len(header):
            raise ValueError(f"a table row has {len(cells)} cells under {len(header)} headings: {list(cells)}")
        lines.append(row(cells))
    return lines
