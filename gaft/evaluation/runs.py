"""Run directories into one :class:`~gaft.evaluation.evaluations.Evaluations` table (docs/method.md §11).

A run directory holds ``results.csv`` (one row per repetition × direction) and ``summary.json``
(:mod:`gaft.evaluation.schema`). :func:`load_runs` finds every run directory below some paths, checks
what the report relies on (keys, unique entries and evaluations, finite F2) and stacks their rows.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from gaft.errors import UserError
from gaft.evaluation.evaluations import NO_RUN, Evaluations, RunInfo
from gaft.evaluation.schema import (
    RESULT_COLUMNS,
    RESULTS_FILE,
    SUMMARY_FILE,
    TEXT_COLUMNS,
    ResultsFileError,
    read_results,
    results_columns,
)

# every number of results.csv except the keys of an evaluation becomes a metric of Evaluations
METRIC_COLUMNS = tuple(c for c in RESULT_COLUMNS if c not in TEXT_COLUMNS and c not in ("repetition", "direction"))
SUMMARY_KEYS = ("method", "run", "adapter_params", "protocol", "references")
# names other commands default to (gaft test names a run gaft_<adapter registry name>)
POOLING_CONTROLS = ("frozen_cls", "frozen_mean")
REFERENCE_KEYS = ("prevalence", "stratified_random_f2", "always_hazard_f2")


class RunDirectoryError(UserError, ValueError):
    """A run directory is missing a file, a column or a key, or holds a malformed value."""


def find_run_dirs(paths: Iterable[str | Path]) -> list[Path]:
    """Every directory at or below ``paths`` that holds both a summary.json and a results.csv, sorted."""
    found: set[Path] = set()
    for raw in paths:
        path = Path(raw)
        if not path.is_dir():
            raise RunDirectoryError(f"{path}: not a directory (expected a run directory or a folder of them)")
        candidates = [path, *(p.parent for p in path.rglob(SUMMARY_FILE))]
        found.update(p.resolve() for p in candidates if (p / SUMMARY_FILE).is_file() and (p / RESULTS_FILE).is_file())
    if not found:
        listed = ", ".join(str(p) for p in paths)
        raise RunDirectoryError(f"no run directory (with {SUMMARY_FILE} and {RESULTS_FILE}) found in: {listed}")
    return sorted(found)


def read_summary(path: Path) -> RunInfo:
    """Read and check ``path/summary.json``."""
    file = Path(path) / SUMMARY_FILE
    try:
        summary = json.loads(file.read_text())
    except json.JSONDecodeError as err:
        raise RunDirectoryError(f"{file}: not valid JSON (line {err.lineno}: {err.msg})") from err
    if not isinstance(summary, dict):
        raise RunDirectoryError(f"{file}: expected a JSON object at the top level")
    missing = [k for k in SUMMARY_KEYS if k not in summary]
    if missing:
        raise RunDirectoryError(f"{file}: missing key(s) {', '.join(missing)} (expected {', '.join(SUMMARY_KEYS)})")
    if not isinstance(summary["method"], str) or not summary["method"]:
        raise RunDirectoryError(f"{file}: key 'method' must be a non-empty string, got {summary['method']!r}")
    run = summary["run"]
    if run is not None and (isinstance(run, bool) or not isinstance(run, int) or run < 0):
        raise RunDirectoryError(f"{file}: key 'run' must be a non-negative integer or null, got {run!r}")
    references = summary["references"]
    if not isinstance(references, dict) or "prevalence" not in references:
        raise RunDirectoryError(f"{file}: key 'references' must be an object with 'prevalence'")
    group, setting = summary.get("group"), summary.get("setting")
    if (group is None) != (setting is None):
        raise RunDirectoryError(f"{file}: keys 'group' and 'setting' go together (got {group!r}, {setting!r})")
    method = summary["method"]
    # frozen CLS and mean pooling are controls of Table 3; frozen rollout is Table 1's frozen row
    default_table = "table3" if group is not None or method in POOLING_CONTROLS else "table1"
    table = summary.get("table") or default_table
    if table not in ("table1", "table3"):
        raise RunDirectoryError(f"{file}: key 'table' must be 'table1' or 'table3', got {table!r}")
    return RunInfo(
        path=Path(path),
        summary=summary,
        method=method,
        run=NO_RUN if run is None else int(run),
        group=None if group is None else str(group),
        setting=None if setting is None else str(setting),
        table=table,
    )


def read_run_results(path: Path) -> dict[str, np.ndarray]:
    """``path/results.csv`` as columns, checked for what pairing and statistics rely on."""
    file = Path(path) / RESULTS_FILE
    try:
        rows = read_results(file)
    except ResultsFileError as err:
        raise RunDirectoryError(str(err)) from err
    if not rows:
        raise RunDirectoryError(f"{file}: no evaluations (only a header)")
    columns = results_columns(rows)
    negative = np.flatnonzero(columns["repetition"] < 0)
    if negative.size:
        line = int(negative[0]) + 2
        raise RunDirectoryError(f"{file}, line {line}, column 'repetition': expected a non-negative integer")
    keys = np.stack([columns["repetition"], columns["direction"]], axis=1)  # [n, 2]
    _, first, counts = np.unique(keys, axis=0, return_index=True, return_counts=True)
    if (counts > 1).any():
        dup = int(first[np.flatnonzero(counts > 1)[0]])
        raise RunDirectoryError(
            f"{file}, line {dup + 2}: repetition {columns['repetition'][dup]}, direction "
            f"{str(columns['direction'][dup])!r} appears more than once"
        )
    if not np.isfinite(columns["f2"]).all():
        line = int(np.flatnonzero(~np.isfinite(columns["f2"]))[0]) + 2
        raise RunDirectoryError(f"{file}, line {line}, column 'f2': expected a finite number")
    return columns


def load_runs(paths: Iterable[str | Path]) -> Evaluations:
    """Find every run directory at or below ``paths`` and load them into one :class:`Evaluations`."""
    infos = [read_summary(p) for p in find_run_dirs(paths)]
    seen: dict[tuple[str, int], Path] = {}
    for info in infos:
        key = (info.label, info.run)
        if key in seen:
            run = "null" if info.run == NO_RUN else info.run
            raise RunDirectoryError(f"{seen[key]} and {info.path} are both {info.label!r}, run {run}")
        seen[key] = info.path
    by_label: dict[str, set[bool]] = {}
    for info in infos:
        by_label.setdefault(info.label, set()).add(info.run == NO_RUN)
    mixed = [label for label, kinds in by_label.items() if len(kinds) > 1]
    if mixed:
        raise RunDirectoryError(f"{mixed[0]!r} has run directories both with and without a run index")
    tables = [read_run_results(info.path) for info in infos]
    sizes = [len(t["f2"]) for t in tables]

    def cat(name: str) -> np.ndarray:
        return np.concatenate([t[name] for t in tables])

    return Evaluations(
        label=np.repeat(np.array([i.label for i in infos], dtype=str), sizes),
        run=np.repeat(np.array([i.run for i in infos], dtype=np.int64), sizes),
        repetition=cat("repetition"),
        # directions are names to pairing and reports; as text they group and sort as they always have
        direction=cat("direction").astype(str),
        heldout_scenario=cat("heldout_scenario"),
        split_id=cat("split_id"),
        metrics={name: cat(name).astype(np.float64) for name in METRIC_COLUMNS},
        source=np.repeat(np.arange(len(infos), dtype=np.int64), sizes),
        runs=tuple(infos),
    )


def references(infos: Sequence[RunInfo]) -> dict[str, float]:
    """The trivial references of a set of runs (mean over runs; they agree when the data do)."""
    out = {}
    for key in REFERENCE_KEYS:
        found = [float(i.summary["references"][key]) for i in infos if key in i.summary["references"]]
        out[key] = float(np.mean(found)) if found else math.nan
    return out
