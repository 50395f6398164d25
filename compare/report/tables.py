"""Markdown table cells and tables, shared by the report and the experiments' sections."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

__all__ = ["fmt_value", "md_table"]


def fmt_value(v: Any, fmt: str, std: Any = None, *, std_fmt: str | None = None) -> str:
    """A table cell: ``format(v, fmt)`` (``± std`` when positive, in ``std_fmt``, default
    ``fmt``), ``-`` for missing or non-finite values, strings unchanged."""
    if isinstance(v, str):
        return v
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    s = format(v, fmt)
    if std is not None and isinstance(std, float) and math.isfinite(std) and std > 0:
        s += f" ± {format(std, std_fmt or fmt)}"
    return s


def md_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """A Markdown table (one string per cell)."""
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines) + "\n"
