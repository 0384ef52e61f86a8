"""How report cells are written: numbers, ± and intervals for Markdown; full precision for CSV and JSON.

A missing value (None or NaN) is "—" in Markdown, an empty cell in CSV and null in JSON.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

DASH = "—"


def missing(value: Any) -> bool:
    """None or a float NaN: a cell without a value."""
    return value is None or (isinstance(value, float) and math.isnan(value))


def num(value: Any, digits: int = 4) -> str:
    """A number with ``digits`` decimals."""
    return DASH if missing(value) else f"{value:.{digits}f}"


def pm(mean: Any, sd: Any, digits: int = 4) -> str:
    """Mean and SD as "0.3500 ± 0.0500", or the mean alone where the SD is undefined."""
    if missing(mean):
        return DASH
    return f"{mean:.{digits}f}" if missing(sd) else f"{mean:.{digits}f} ± {sd:.{digits}f}"


def interval(estimate: Any, low: Any, high: Any) -> str:
    """A signed estimate and its interval: "+0.3150 [0.2350, 0.3904]"."""
    if missing(estimate):
        return DASH
    return f"{estimate:+.4f} [{low:.4f}, {high:.4f}]"


def format_params(count: int | None) -> str:
    """Adapter parameter count as in the paper: "none", "0.05M", "2.06M"."""
    if count is None:
        return DASH
    return "none" if count == 0 else f"{count / 1e6:.2f}M"


def markdown_table(header: Sequence[str], body: Iterable[Sequence[str]]) -> str:
    """A GitHub-flavoured Markdown table of already formatted cells."""
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(cells) + " |" for cells in body]
    return "\n".join(lines) + "\n"


def _csv_cell(value: Any) -> Any:
    # ten significant digits: enough to compare with recorded tables, short enough to read
    return f"{value:.10g}" if isinstance(value, float) else value


def csv_text(rows: Sequence[dict[str, Any]], columns: Sequence[str]) -> str:
    """CSV of ``rows`` with ``columns`` as header; keys a row lacks and missing values are empty cells."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        writer.writerow(["" if missing(row.get(c)) else _csv_cell(row.get(c)) for c in columns])
    return buffer.getvalue()


def jsonable(value: Any) -> Any:
    """``value`` with NumPy scalars, paths and non-finite floats made JSON-ready (non-finite → None)."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Path):
        return str(value)
    return value
