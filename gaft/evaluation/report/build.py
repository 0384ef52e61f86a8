"""Reports from run directories (docs/method.md §11): Tables 1-3 and Figure 2 as Markdown, CSV and PNG.

:func:`build_report` reads every run directory below the given paths (:mod:`gaft.evaluation.runs`),
computes the statistics of :mod:`gaft.evaluation.stats`, sets the paper's figures beside ours where the
method names match (:mod:`~gaft.evaluation.report.tables`), draws Figure 2
(:mod:`~gaft.evaluation.report.figure`) and writes ``table1.{md,csv}``, ``table2.{md,csv}``,
``table3.{md,csv}``, ``paired.{md,csv}``, ``events.{md,csv}`` (event level), ``figure2.png``, ``report.md``
(:mod:`~gaft.evaluation.report.text`) and ``report.json`` to the output directory, each atomically.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from gaft.evaluation.report.cells import csv_text, jsonable
from gaft.evaluation.report.figure import figure2
from gaft.evaluation.report.tables import (
    EVENT_TABLE_COLUMNS,
    PAIRED_COLUMNS,
    TABLE1_COLUMNS,
    TABLE2_COLUMNS,
    TABLE3_COLUMNS,
    event_table,
    event_table_markdown,
    paired_markdown,
    paired_table,
    table1,
    table1_labels,
    table1_markdown,
    table2,
    table2_markdown,
    table3,
    table3_markdown,
)
from gaft.evaluation.report.text import checked_references, collect_notes, protocol_text, report_markdown
from gaft.evaluation.runs import load_runs
from gaft.io import atomic_write


def build_report(
    run_dirs: Sequence[str | Path] | str | Path,
    out_dir: str | Path,
    reference: str = "gaft_qkv_mlp",
    draws: int = 10_000,
    seed: int = 0,
    progress: bool = False,
) -> dict[str, Any]:
    """Build the study report from run directories (or folders of them) into ``out_dir``.

    Args:
        run_dirs: run directories (with summary.json and results.csv) or folders searched for them.
        out_dir: where the tables, figure and report.md are written (atomically).
        reference: the method every other Table 1 method is compared with in paired ΔF2.
        draws: hierarchical-bootstrap draws per comparison.
        seed: seed of the bootstrap and of the figure's jitter.
        progress: show a progress bar over the bootstrap comparisons.

    Returns:
        JSON-ready dict with keys table1, table2, table3, paired, events (lists of row dicts), notes, files
        (name → path), reference, draws, seed; also written as report.json.
    """
    if isinstance(run_dirs, str | Path):
        run_dirs = [run_dirs]
    if draws < 1:
        raise ValueError(f"draws must be at least 1, got {draws}")
    out = Path(out_dir)
    evaluations = load_runs(run_dirs)
    report_notes: list[str] = []
    summary_notes = collect_notes(evaluations)
    protocol = protocol_text(evaluations, report_notes)
    refs = checked_references(evaluations, report_notes)

    labels = table1_labels(evaluations)
    rows1 = table1(evaluations, labels, refs, report_notes)
    rows2 = table2(evaluations, labels, refs)
    rows3 = table3(evaluations, refs)
    rows_events = event_table(evaluations, [*labels, *(lab for lab in evaluations.entries() if lab not in labels)])

    if reference in evaluations.labels():
        others = [lab for lab in labels if lab != reference]
        if progress:
            from rich.progress import Progress

            with Progress(transient=True) as bar:
                task = bar.add_task(f"bootstrap ({draws} draws)", total=len(others))
                paired = paired_table(
                    evaluations, reference, labels, draws, seed, report_notes, progress=lambda: bar.advance(task)
                )
        else:
            paired = paired_table(evaluations, reference, labels, draws, seed, report_notes)
    else:
        paired = []
        report_notes.append(f"reference method {reference!r} is not among the runs; no paired ΔF2 computed")

    markdown = {
        "table1": table1_markdown(rows1),
        "table2": table2_markdown(rows2),
        "table3": table3_markdown(rows3),
        "paired": paired_markdown(paired, reference),
        "events": event_table_markdown(rows_events),
    }
    png = figure2(evaluations, labels, paired, refs, reference, seed)
    files: dict[str, Path] = {}
    for name, columns, rows in (
        ("table1", TABLE1_COLUMNS, rows1),
        ("table2", TABLE2_COLUMNS, rows2),
        ("table3", TABLE3_COLUMNS, rows3),
        ("paired", PAIRED_COLUMNS, paired),
        ("events", EVENT_TABLE_COLUMNS, rows_events),
    ):
        files[f"{name}.md"] = out / f"{name}.md"
        atomic_write(files[f"{name}.md"], markdown[name])
        files[f"{name}.csv"] = out / f"{name}.csv"
        atomic_write(files[f"{name}.csv"], csv_text(rows, columns))
    files["figure2.png"] = out / "figure2.png"
    atomic_write(files["figure2.png"], png)
    files["report.md"] = out / "report.md"
    atomic_write(
        files["report.md"],
        report_markdown(evaluations, markdown, refs, reference, draws, seed, protocol, summary_notes, report_notes),
    )
    files["report.json"] = out / "report.json"
    result = {
        "reference": reference,
        "draws": draws,
        "seed": seed,
        "references": refs,
        "table1": rows1,
        "table2": rows2,
        "table3": rows3,
        "paired": paired,
        "events": rows_events,
        "notes": summary_notes + report_notes,
        "run_dirs": [str(i.path) for i in evaluations.runs],
        "files": {k: str(v) for k, v in files.items()},
    }
    result = jsonable(result)
    atomic_write(files["report.json"], json.dumps(result, indent=2, allow_nan=False) + "\n")
    return result
