"""Markdown tables, one way for every report: the experiments' summaries, the benchmark's sections, the scripts'.

A cell is a string, written as ``| text |``; ``None`` is a blank cell, ``| |`` (nothing recorded: a run not
run yet), so a blank stays distinguishable from a value that formats to the empty string. A row shorter than
the header is padded with blank cells.
"""

from __future__ import annotations

from collections.abc import Sequence

Cell = str | None


def table_row(cells: Sequence[Cell], width: int = 0) -> str:
    """One row ``| a | b |``, padded with blank cells to ``width`` columns."""
    padded = [*cells, *([None] * (width - len(cells)))]
    return "|" + "|".join(" " if c is None else f" {c} " for c in padded) + "|"


def table(header: Sequence[str], rows: Sequence[Sequence[Cell]], align: Sequence[str] | None = None) -> list[str]:
    """The lines of a table: the header, the separator (``align``: one ``---`` or ``---:`` per column; default
    ``---`` for every column) and ``rows``, each padded to the header's width."""
    seps = list(align) if align is not None else ["---"] * len(header)
    if len(seps) != len(header):
        raise ValueError(f"align has {len(seps)} entries for {len(header)} columns")
    if any(len(r) > len(header) for r in rows):
        raise ValueError(f"a row has more than the header's {len(header)} cells")
    return [table_row(header), "|" + "|".join(seps) + "|", *(table_row(r, len(header)) for r in rows)]
