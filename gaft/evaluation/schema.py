"""The run directory: what ``gaft test``, ``gaft loso`` and ``gaft supervised`` write and ``gaft report`` reads.

``RUN/results.csv`` holds one row per (repetition, direction) with :data:`RESULT_COLUMNS`;
``RUN/summary.json`` the means, SDs, counts and references of the run. :func:`read_results` is the one
reader of ``results.csv``, for the protocol (resuming) and the report alike.

The last columns, :data:`EVENT_COLUMNS`, are event-level results on the held-out test set
(:mod:`gaft.evaluation.events`): ``events`` (failure sequences of the held-out scenario), ``event_recall``,
``mean_lead_frames`` (over detected events), ``false_alarms`` (alarm onsets on the test normals) and
``false_alarms_per_1k`` (per 1,000 test normal frames). They are empty (NaN) where the features have no
``sequence``. Files written before these columns existed read with them as NaN.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from gaft.errors import UserError

RESULTS_FILE = "results.csv"
SUMMARY_FILE = "summary.json"
RESULT_COLUMNS = (
    "repetition",
    "direction",
    "heldout_scenario",
    "split_id",
    "threshold",
    "tp",
    "fp",
    "fn",
    "tn",
    "f2",
    "recall",
    "precision",
    "inner_cv_f2",
    "outer_train_f2",
    "predicted_positive_rate",
    "zero_recall",
    "events",
    "event_recall",
    "mean_lead_frames",
    "false_alarms",
    "false_alarms_per_1k",
)
EVENT_COLUMNS = RESULT_COLUMNS[RESULT_COLUMNS.index("events"):]
TEXT_COLUMNS = ("heldout_scenario", "split_id")
INT_COLUMNS = ("repetition", "direction", "tp", "fp", "fn", "tn", "zero_recall")
COUNT_COLUMNS = ("events", "false_alarms")  # integers where known, NaN where not
# spellings of a missing number that files written by hand or by other tools use
MISSING_NUMBERS = ("", "nan", "na", "none", "null")


class ResultsFileError(UserError, ValueError):
    """A results.csv lacks a column, or one of its cells does not hold the type its column needs."""


def _cell(text: str | None, column: str, file: Path, line: int) -> Any:
    if text is None:
        raise ResultsFileError(f"{file}, line {line}: the row ends before column {column!r}")
    if column in TEXT_COLUMNS:
        return text
    if column in INT_COLUMNS:
        try:
            return int(text)
        except ValueError:
            raise ResultsFileError(
                f"{file}, line {line}, column {column!r}: expected an integer, got {text!r}"
            ) from None
    stripped = text.strip()
    if stripped.lower() in MISSING_NUMBERS:
        return math.nan
    if column in COUNT_COLUMNS:
        try:
            return int(stripped)
        except ValueError:
            raise ResultsFileError(
                f"{file}, line {line}, column {column!r}: expected an integer or an empty cell, got {stripped!r}"
            ) from None
    try:
        return float(stripped)
    except ValueError:
        raise ResultsFileError(f"{file}, line {line}, column {column!r}: expected a number, got {stripped!r}") from None


def missing_columns(path: str | Path) -> list[str]:
    """Columns of :data:`RESULT_COLUMNS` that the header of the ``results.csv`` at ``path`` lacks."""
    with Path(path).open(newline="") as handle:
        header = next(csv.reader(handle), None) or []
    return [c for c in RESULT_COLUMNS if c not in header]


def read_results(path: str | Path) -> list[dict[str, Any]]:
    """Rows of the ``results.csv`` at ``path``, typed, in file order.

    ``repetition``, ``direction``, the confusion counts and ``zero_recall`` are ints; ``heldout_scenario``
    and ``split_id`` are kept as written; ``events`` and ``false_alarms`` are ints or NaN; every other column
    is a float, NaN where the cell is empty or spells a missing number. Missing :data:`EVENT_COLUMNS` (a
    file written before them) read as NaN. A header-only file gives no rows. Raises
    :class:`ResultsFileError` naming the file, the line and the column.
    """
    file = Path(path)
    with file.open(newline="") as handle:
        reader = csv.DictReader(handle)
        fields = reader.fieldnames or []
        missing = [c for c in RESULT_COLUMNS if c not in fields and c not in EVENT_COLUMNS]
        if missing:
            raise ResultsFileError(f"{file}, line 1: missing column(s) {', '.join(missing)}")
        present = set(fields)
        return [{c: _cell(raw[c], c, file, i + 2) if c in present else math.nan for c in RESULT_COLUMNS}
                for i, raw in enumerate(reader)]


def results_columns(rows: Sequence[Mapping[str, Any]]) -> dict[str, np.ndarray]:
    """Rows of :func:`read_results` as columns: column name → [n] array (int64, float64 or str by column)."""
    columns: dict[str, np.ndarray] = {}
    for c in RESULT_COLUMNS:
        dtype = str if c in TEXT_COLUMNS else np.int64 if c in INT_COLUMNS else np.float64
        columns[c] = np.array([row[c] for row in rows], dtype=dtype)
    return columns


def _cell_text(value: Any) -> str:
    return repr(value) if isinstance(value, float) else str(value)


def results_text(rows: list[dict[str, Any]]) -> str:
    """The ``results.csv`` text of ``rows`` (floats as ``repr``, so the file reads back bit for bit)."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(RESULT_COLUMNS)
    for row in rows:
        writer.writerow([_cell_text(row[c]) for c in RESULT_COLUMNS])
    return buffer.getvalue()
