"""Reports from run directories (docs/method.md §11): Tables 1-3 and Figure 2 as Markdown, CSV and PNG.

:func:`build_report` reads every run directory below the given paths (:mod:`gaft.evaluation.runs`),
computes the statistics of :mod:`gaft.evaluation.stats`, sets the paper's figures beside ours where the
method names match (:mod:`~gaft.evaluation.report.tables`), draws Figure 2
(:mod:`~gaft.evaluation.report.figure`) and writes ``table1.{md,csv}``, ``table2.{md,csv}``,
``table3.{md,csv}``, ``paired.{md,csv}``, ``events.{md,csv}`` (event level), ``stage1.{md,csv}`` and
``stage1/*.png`` (Stage 1 evidence, :mod:`~gaft.evaluation.report.stage1`), ``figure2.png``, ``report.md``
(:mod:`~gaft.evaluation.report.text`) and ``report.json`` to the output directory, each atomically.
Backbones are named for what they are (:mod:`gaft.evaluation.provenance`): a frozen tiny random ViT is
not "Frozen DINOv2", and report.md then says first that the paper's columns are not comparable.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from gaft.errors import UserError
from gaft.evaluation.provenance import adapter_record, backbones, lora_scale
from gaft.evaluation.report.cells import csv_text, jsonable
from gaft.evaluation.report.events import EVENT_TABLE_COLUMNS, event_table, event_table_markdown
from gaft.evaluation.report.figure import figure2
from gaft.evaluation.report.paired import PAIRED_COLUMNS, paired_markdown, paired_table
from gaft.evaluation.report.stage1 import STAGE1_COLUMNS, figure_files, stage1_markdown, stage1_runs, stage1_table
from gaft.evaluation.report.tables import (
    TABLE1_COLUMNS,
    TABLE2_COLUMNS,
    TABLE3_COLUMNS,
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
from gaft.evaluation.schema import RESULTS_FILE, SUMMARY_FILE
from gaft.io import atomic_write

DEFAULT_REFERENCE = "gaft_qkv_mlp"


class ReportError(UserError, ValueError):
    """A report asked for something its run directories do not hold (a reference method, a run that did not
    finish); the message names it."""


def build_report(
    run_dirs: Sequence[str | Path] | str | Path,
    out_dir: str | Path,
    reference: str = DEFAULT_REFERENCE,
    draws: int = 10_000,
    seed: int = 0,
    progress: bool = False,
) -> dict[str, Any]:
    """Build the study report from run directories (or folders of them) into ``out_dir``.

    Args:
        run_dirs: run directories (with summary.json and results.csv) or folders searched for them; Stage 1
            folders (with stage1_evidence.json) may be given too, their evidence joins the Stage 1 table.
        out_dir: where the tables, figure and report.md are written (atomically).
        reference: the method every other Table 1 method is compared with in paired ΔF2; one that is not among
            the runs is refused (the default only earns a note: a study without a GAFT method has no ΔF2).
        draws: hierarchical-bootstrap draws per comparison.
        seed: seed of the bootstrap and of the figure's jitter.
        progress: show a progress bar over the bootstrap comparisons.

    Returns:
        JSON-ready dict with keys table1, table2, table3, paired, events, stage1 (lists of row dicts), backbones
        (entry → backbone), notes, files (name → path), reference, draws, seed; also written as report.json.
    """
    if isinstance(run_dirs, str | Path):
        run_dirs = [run_dirs]
    if draws < 1:
        raise ReportError(f"draws must be at least 1, got {draws}")
    out = Path(out_dir)
    report_notes: list[str] = incomplete_runs(run_dirs)  # a folder given that holds no finished run is refused
    evaluations = load_runs(run_dirs)  # a Stage 1 folder among them holds no run directory and adds none
    if reference not in evaluations.labels() and reference != DEFAULT_REFERENCE:
        raise ReportError(f"reference method {reference!r} is not among the runs (methods: "
                          f"{', '.join(sorted(evaluations.labels()))}); pass one of them as the reference")
    summary_notes = collect_notes(evaluations)
    protocol = protocol_text(evaluations, report_notes)
    refs = checked_references(evaluations, report_notes)

    runs1 = stage1_runs(evaluations, run_dirs, report_notes)
    found = backbones(evaluations.runs, [r.record for r in runs1])
    names = {label: b.text for label, b in found.items()}
    scales = {label: lora_scale(adapter_record(infos[0])) for label, infos in evaluations.entries().items()}
    labels = table1_labels(evaluations)
    rows1 = table1(evaluations, labels, refs, report_notes, names)
    rows2 = table2(evaluations, labels, refs, names)
    rows3 = table3(evaluations, refs, names, scales)
    rows_events = event_table(evaluations, [*labels, *(lab for lab in evaluations.entries() if lab not in labels)],
                              names)
    rows_stage1 = stage1_table(runs1)

    paired = _paired(evaluations, reference, labels, draws, seed, report_notes, names, progress)

    markdown = {"table1": table1_markdown(rows1), "table2": table2_markdown(rows2), "table3": table3_markdown(rows3),
                "paired": paired_markdown(paired, reference, names), "events": event_table_markdown(rows_events),
                "stage1": stage1_markdown(rows_stage1)}
    tables = {"table1": rows1, "table2": rows2, "table3": rows3, "paired": paired, "events": rows_events,
              "stage1": rows_stage1}
    files = _write_tables(out, tables, markdown)
    files["figure2.png"] = out / "figure2.png"
    atomic_write(files["figure2.png"], figure2(evaluations, labels, paired, refs, reference, seed, names))
    for name, data in figure_files(runs1).items():
        files[name] = out / name
        atomic_write(files[name], data)
    shown = _stage1_figures_shown(rows_stage1)
    files["report.md"] = out / "report.md"
    atomic_write(
        files["report.md"],
        report_markdown(evaluations, markdown, refs, reference, draws, seed, protocol, summary_notes, report_notes,
                        names, shown),
    )
    files["report.json"] = out / "report.json"
    result = jsonable({"reference": reference, "draws": draws, "seed": seed, "references": refs, **tables,
                       "backbones": {lab: {"name": b.name, "random_init": b.random_init, "text": b.text}
                                     for lab, b in found.items()},
                       "notes": summary_notes + report_notes, "run_dirs": [str(i.path) for i in evaluations.runs],
                       "files": {k: str(v) for k, v in files.items()}})
    atomic_write(files["report.json"], json.dumps(result, indent=2, allow_nan=False) + "\n")
    return result


def _paired(evaluations, reference: str, labels: list[str], draws: int, seed: int, report_notes: list[str],
            names: dict[str, str], progress: bool) -> list[dict]:
    """Paired ΔF2 of ``reference`` against the other Table 1 entries (none, with a note, without the reference)."""
    if reference not in evaluations.labels():
        report_notes.append(f"reference method {reference!r} is not among the runs; no paired ΔF2 computed")
        return []
    if not progress:
        return paired_table(evaluations, reference, labels, draws, seed, report_notes, backbones=names)
    from rich.progress import Progress

    others = [lab for lab in labels if lab != reference]
    with Progress(transient=True) as bar:
        task = bar.add_task(f"bootstrap ({draws} draws)", total=len(others))
        return paired_table(evaluations, reference, labels, draws, seed, report_notes,
                            progress=lambda: bar.advance(task), backbones=names)


TABLE_COLUMNS = {"table1": TABLE1_COLUMNS, "table2": TABLE2_COLUMNS, "table3": TABLE3_COLUMNS,
                 "paired": PAIRED_COLUMNS, "events": EVENT_TABLE_COLUMNS, "stage1": STAGE1_COLUMNS}


def _write_tables(out: Path, tables: dict[str, list[dict]], markdown: dict[str, str]) -> dict[str, Path]:
    """``NAME.md`` and ``NAME.csv`` of every table, atomically; returns file name → path."""
    files: dict[str, Path] = {}
    for name, rows in tables.items():
        files[f"{name}.md"] = out / f"{name}.md"
        atomic_write(files[f"{name}.md"], markdown[name])
        files[f"{name}.csv"] = out / f"{name}.csv"
        atomic_write(files[f"{name}.csv"], csv_text(rows, TABLE_COLUMNS[name]))
    return files


def _stage1_figures_shown(rows_stage1: list[dict]) -> list[tuple[str, str]]:
    """(caption, figure file) per Stage 1 entry for report.md: its first run's figure."""
    shown: dict[str, tuple[str, str]] = {}
    for row in rows_stage1:
        if row["figure"] and row["entry"] not in shown:
            run = "" if row["run"] is None else f", run {row['run']}"
            shown[row["entry"]] = (f"{row['entry']}{run}", row["figure"])
    return list(shown.values())


def incomplete_runs(run_dirs: Sequence[str | Path]) -> list[str]:
    """Notes naming the unfinished run directories below the folders given (one of the two files missing);
    :class:`ReportError` when a folder given holds no finished run and no Stage 1 evidence at all.

    A report of "1 run directory" from two folders given would otherwise drop the unfinished one in silence.
    """
    notes = []
    for given in (Path(p) for p in run_dirs):
        if not given.is_dir():
            continue  # load_runs names it
        found = {p.parent for name in (SUMMARY_FILE, RESULTS_FILE) for p in given.rglob(name)}
        if (given / SUMMARY_FILE).is_file() or (given / RESULTS_FILE).is_file():
            found.add(given)
        done = {d for d in found if (d / SUMMARY_FILE).is_file() and (d / RESULTS_FILE).is_file()}
        unfinished = sorted(found - done)
        if not done and not any(given.rglob("stage1_evidence.json")):
            what = (f"{_missing(unfinished[0])} in {unfinished[0]}: an evaluation that did not finish? Run it "
                    "again (it resumes), or leave it out") if unfinished else \
                f"no {SUMMARY_FILE} and {RESULTS_FILE} below it (expected a run directory or a folder of them)"
            raise ReportError(f"{given}: not a finished run directory: {what}")
        notes += [f"{d}: left out, not a finished run directory ({_missing(d)})" for d in unfinished]
    return notes


def _missing(folder: Path) -> str:
    return " and ".join(f"{name} missing" for name in (SUMMARY_FILE, RESULTS_FILE) if not (folder / name).is_file())
