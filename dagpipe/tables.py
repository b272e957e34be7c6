"""Tables of runs: the cells, the aligned text and Markdown forms the CLI prints and writes, and CSV."""

from __future__ import annotations

import csv
import io
from typing import Any, Mapping, Sequence

__all__ = ["format_cell", "scalars", "render", "csv_text", "columns_of", "table_json", "TABLE_FORMAT"]

TABLE_FORMAT = "dagpipe-table/1"  # what a JSON table file says it is (``table_json``), for the report to find


def format_cell(value: Any) -> str:
    """A table cell: 4 significant digits, large numbers whole, None as ``-``."""
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.4g}" if abs(value) < 1e4 else f"{value:.0f}"
    return str(value)


def scalars(metrics: Mapping[str, Any] | None) -> dict[str, Any]:
    """The entries of a metrics summary that fit in a table cell."""
    return {k: v for k, v in (metrics or {}).items() if isinstance(v, (int, float, str, type(None)))}


def numeric(metrics: Mapping[str, Any] | None) -> dict[str, int | float]:
    """The entries of a metrics summary that are numbers (a bool is none; NaN and infinities are)."""
    return {k: v for k, v in (metrics or {}).items() if isinstance(v, (int, float)) and not isinstance(v, bool)}


def columns_of(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    """Every key of the rows, in the order they first appear."""
    return list(dict.fromkeys(k for r in rows for k in r))


def markdown_cell(text: Any) -> str:
    """A value as one Markdown table cell: its lines joined, and a pipe inside it escaped (it would end the cell)."""
    return " ".join(str(text).split()).replace("|", "\\|")


def render(rows: Sequence[Mapping[str, Any]], columns: Sequence[str]) -> tuple[str, str]:
    """The rows as an aligned text table and as a Markdown table."""
    cells = [[format_cell(r.get(c)) for c in columns] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) if cells else len(c) for i, c in enumerate(columns)]
    text = "\n".join(
        ["  ".join(c.ljust(w) for c, w in zip(columns, widths))]
        + ["  ".join(v.rjust(w) if i else v.ljust(w) for i, (v, w) in enumerate(zip(row, widths))) for row in cells]
    )

    def escaped(cells: Sequence[str]) -> str:
        return "| " + " | ".join(markdown_cell(c) for c in cells) + " |"

    markdown = "\n".join(
        [escaped(columns), "|" + "|".join("---" if i == 0 else "---:" for i in range(len(columns))) + "|"] + [escaped(row) for row in cells]
    )
    return text, markdown


def csv_text(rows: Sequence[Mapping[str, Any]]) -> str:
    table = io.StringIO()
    writer = csv.DictWriter(table, fieldnames=columns_of(rows))
    writer.writeheader()
    writer.writerows(rows)
    return table.getvalue()


def table_json(rows: Sequence[Mapping[str, Any]], columns: Sequence[str], title: str | None = None) -> dict[str, Any]:
    """A table as the report reads it back: its columns in order and each row's values (not their printed form)."""
    return {"format": TABLE_FORMAT, "title": title, "columns": list(columns), "rows": [{c: r.get(c) for c in columns} for r in rows]}
