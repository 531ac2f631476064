"""Markdown helpers shared by the preliminary experiments."""
from __future__ import annotations


def markdown_table(headers: list[str], rows: list[list]) -> str:
    """A GitHub Markdown table; floats as given (format them before)."""
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def fmt(value, digits: int = 2) -> str:
    """A number for a table: None as '-', large ratios in scientific form."""
    if value is None:
        return "-"
    if value == float("inf"):
        return "inf"
    if isinstance(value, int):
        return str(value)
    if abs(value) >= 1e4:
        return f"{value:.1e}"
    return f"{value:.{digits}f}"
