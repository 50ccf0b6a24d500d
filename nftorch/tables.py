"""Text for result tables: one number formatter and one markdown-table writer.

Used by the command line's summaries, the campaign report, the benchmark and the experiment
scripts (``experiments/common.py`` re-exports both), so that every table nftorch writes reads
the same way.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

#: separator cell of a column per ``align`` value of :func:`markdown_table`
ALIGN = {"": "---", "right": "---:"}


def fmt(value: Any, spec: str = ".1f", none: str = "n/a") -> str:
    """``value`` formatted with ``spec``; None, NaN and infinities as ``none``."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return none
    return format(value, spec)


def markdown_table(headers: Sequence[str], rows: Sequence[Sequence[Any]],
                   align: Sequence[str] | None = None) -> str:
    """A GitHub markdown table (cells converted with ``str``, ``|`` escaped, newlines as spaces).

    ``align``: one of :data:`ALIGN`'s keys per column (``"right"`` for numbers); default all left.
    """
    def cell(v: Any) -> str:
        return str(v).replace("|", "\\|").replace("\n", " ")

    marks = [ALIGN[a] for a in (align if align is not None else [""] * len(headers))]
    if len(marks) != len(headers):
        raise ValueError(f"markdown_table: {len(marks)} alignments for {len(headers)} columns")
    lines = ["| " + " | ".join(map(cell, headers)) + " |", "|" + "".join(m + "|" for m in marks)]
    lines += ["| " + " | ".join(map(cell, r)) + " |" for r in rows]
    return "\n".join(lines)
