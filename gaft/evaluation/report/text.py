"""The text of report.md (docs/method.md §11).

Whether the paper's columns are comparable (first lines), how the numbers were made, the tables, Figure 2,
the Stage 1 evidence, notes, run directories.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence

import numpy as np

from gaft.evaluation import paper
from gaft.evaluation.evaluations import NO_RUN, Evaluations
from gaft.evaluation.report.cells import markdown_table
from gaft.evaluation.report.tables import CI_LEVEL, entry_name
from gaft.evaluation.runs import references
from gaft.evaluation.stats import run_and_method_stats


def collect_notes(evaluations: Evaluations) -> list[str]:
    """Notes of the summaries, each once, with the entries that carry it and in how many run directories."""
    holders: dict[str, list[str]] = {}
    for info in evaluations.runs:
        for note in info.summary.get("notes") or []:
            holders.setdefault(str(note), []).append(info.label)
    out = []
    for note, labels in holders.items():
        where = "; ".join(sorted(set(labels)))
        out.append(f"{note} ({where}: {len(labels)} run director{'y' if len(labels) == 1 else 'ies'})")
    return out


def protocol_text(evaluations: Evaluations, notes: list[str]) -> str:
    """One line of the protocol settings; a note in ``notes`` where run directories used different ones."""
    protocols = {json.dumps(i.summary["protocol"], sort_keys=True) for i in evaluations.runs}
    if len(protocols) > 1:
        notes.append(f"run directories use {len(protocols)} different protocols; pairing needs identical splits")
    proto = evaluations.runs[0].summary["protocol"]
    parts = [f"{k} {proto[k]}" for k in ("seed", "repetitions", "folds", "beta", "normal_split_by") if k in proto]
    if "scenarios" in proto:
        parts.append("scenarios " + ", ".join(map(str, proto["scenarios"])))
    return "; ".join(parts)


def checked_references(evaluations: Evaluations, notes: list[str]) -> dict[str, float]:
    """The trivial references of all runs; a note in ``notes`` where their test prevalences differ."""
    refs = references(evaluations.runs)
    values = {round(float(i.summary["references"]["prevalence"]), 9) for i in evaluations.runs}
    if len(values) > 1:
        notes.append(f"test prevalence differs between run directories ({sorted(values)}); references show the mean")
    return refs


def comparability(backbones: Mapping[str, str] | None) -> list[str]:
    """The report's first lines when a backbone is not DINOv2 with its weights: the paper's columns do not compare."""
    others = sorted({text for text in (backbones or {}).values() if text != paper.DINOV2})
    if not others:
        return []
    return [
        "> **The paper's columns are not comparable with these numbers.** These evaluations use "
        f"{' and '.join(others)} as the backbone, not DINOv2 ViT-S/14 with its released weights; the paper's "
        "figures beside ours show the layout of its tables, not a target. The Stage 1 evidence (below) says "
        "whether geometry anchoring happened.",
        "",
    ]


def stage1_text(table: str, figures: Sequence[tuple[str, str]]) -> list[str]:
    """The Stage 1 evidence section: the table, what it measures, and one figure per Stage 1 entry."""
    lines = ["## Stage 1 evidence: did the rollout move onto M*?", "", table]
    lines.append(
        "On the held-out traversal sequences of each Stage 1 run (validation split, whole sequences), with the "
        "adapter Stage 2 uses: L_geo (Eq. 4) and r(R, M*), the Pearson correlation of the rollout R and the prior "
        "M* over valid-depth pixels (mean over frames with a usable prior), with the adapters off (frozen) and on "
        "(adapted), and L_KL (Eq. 5) of the adapted CLS token. Geometry anchoring happened where L_geo falls and r "
        "rises from frozen to adapted at a small L_KL; this holds even where LOSO cannot show it (a tiny random "
        "ViT). Held-out frames: with a usable prior / all."
    )
    lines.append("")
    for caption, file in figures:
        lines += [f"![Stage 1 evidence: {caption}]({file})", "", f"RGB | M* | R frozen | R adapted: {caption}.", ""]
    return lines


def report_markdown(
    evaluations: Evaluations,
    tables: dict[str, str],
    refs: dict[str, float],
    reference: str,
    draws: int,
    seed: int,
    protocol: str,
    summary_notes: list[str],
    report_notes: list[str],
    backbones: Mapping[str, str] | None = None,
    stage1_figures: Sequence[tuple[str, str]] = (),
) -> str:
    """report.md: comparability, method, references, the tables' Markdown (``tables``), Figure 2, Stage 1
    evidence (``tables["stage1"]`` and ``stage1_figures``, (caption, file) pairs), notes and run directories.
    """
    infos = evaluations.entries()
    lines = ["# GAFT study report", ""]
    lines += comparability(backbones)
    lines += _method_section(evaluations, refs, reference, draws, seed, protocol, backbones)
    lines += ["## Table 1: LOSO hazard identification", "", tables["table1"], ""]
    lines += ["## Table 2: within-scenario fit vs cross-scenario transfer", "", tables["table2"]]
    lo, hi = paper.TABLE2_RANGES["predicted_positive_pct"]
    zlo, zhi = paper.TABLE2_RANGES["zero_recall_pct"]
    lines += [
        f"The paper reports, over its supervised PEFT methods, predicted-positive rates of {lo}–{hi}% and "
        f"zero recall in {zlo}–{zhi}% of evaluation folds.",
        "",
    ]
    lines += ["## Table 3: pooling control and ablations", "", tables["table3"], ""]
    lines += ["## Paired ΔF2", "", tables["paired"], ""]
    if "events" in tables:
        lines += _events_section(evaluations, tables["events"])
    lines += ["## Figure 2", "", "![Figure 2: repeated-LOSO F2 and paired ΔF2](figure2.png)", ""]
    lines.append(
        "Left: a faint point is one repetition (mean over directions); a coloured circle and bar, one run's mean ± "
        "SD over repetitions; a black square and bar, the mean ± SD of run means (diamond: a method without "
        "runs, mean ± SD over its repetitions). Dashed: stratified random; dotted: always hazard. Right: paired "
        f"ΔF2 of {entry_name(reference, backbones)} vs each method with {CI_LEVEL:.0%} intervals; hollow grey: the "
        "paper's."
    )
    lines.append("")
    if "stage1" in tables:
        lines += stage1_text(tables["stage1"], stage1_figures)
    lines += _notes_and_runs(infos, summary_notes, report_notes)
    return "\n".join(lines)


def _method_section(evaluations: Evaluations, refs: dict[str, float], reference: str, draws: int, seed: int,
                    protocol: str, backbones: Mapping[str, str] | None) -> list[str]:
    """What the numbers are: the runs, the protocol, the statistics, the trivial references, the sizes."""
    infos = evaluations.entries()
    f2 = run_and_method_stats(evaluations, "f2")[1]
    lines: list[str] = []
    lines.append(
        f"Built from {len(evaluations.runs)} run directories ({len(evaluations)} evaluations). Protocol: {protocol}."
    )
    lines.append("")
    lines.append(
        "Each repetition's score is the mean over its LOSO directions; a run is summarised by the mean and SD "
        "over its repetitions, a method by the mean ± SD of its run means (methods without Stage-1 runs, such "
        "as the frozen backbone: mean ± SD over repetitions). Paired ΔF2 match evaluations on (run, repetition, "
        f"direction); intervals are {CI_LEVEL:.0%} percentile intervals of a hierarchical bootstrap (runs, then "
        f"each run's paired evaluations, resampled with replacement) with {draws} draws, seed {seed}, "
        f"reference method {entry_name(reference, backbones)} (`{reference}`)."
    )
    lines.append("")
    pi = refs["prevalence"]
    lines.append(
        f"Trivial references at test prevalence π = {pi:.4f}: stratified random F2 = π = "
        f"{refs['stratified_random_f2']:.4f} (the paper's chance line); always hazard F2 = 5π/(4π+1) = "
        f"{refs['always_hazard_f2']:.4f}. A method is only useful where it beats both."
    )
    lines.append("")
    lines.append(
        "Runs × repetitions per entry: "
        + ", ".join(f"`{label}` {f2.row(label)['n_runs']} × {f2.row(label)['n_repetitions']}" for label in infos)
        + "."
    )
    lines.append("")
    return lines


def _events_section(evaluations: Evaluations, table: str) -> list[str]:
    """The event-level table with what its columns mean."""
    lines = ["## Event level: held-out failure sequences and false alarms", "", table]
    has_events = any(
        np.isfinite(evaluations.metrics[name]).any() for name in ("event_recall", "false_alarms_per_1k")
        if name in evaluations.metrics
    )
    lines += [
        "On each held-out test set, a failure sequence of the held-out scenario is detected when one of its "
        "frames reaches the probe's threshold (1/1 alarm); lead is the frames from the first such frame to the "
        "sequence's last pre-intervention frame; a false alarm is an alarm onset on the test normals, grouped "
        "by sequence in frame order, per 1,000 test normal frames (definitions: "
        "`gaft.evaluation.events`). Mean ± SD as in Table 1."
        + ("" if has_events else " No run directory holds event-level values: their features had no "
           "`sequence`, or their results.csv predates the event columns."),
        "",
    ]
    return lines


def _notes_and_runs(infos, summary_notes: list[str], report_notes: list[str]) -> list[str]:
    """The notes of the summaries and of the report, then every run directory by entry."""
    lines: list[str] = []
    if summary_notes or report_notes:
        lines += ["## Notes", ""]
        lines += [f"- {n}" for n in summary_notes]
        lines += [f"- {n}" for n in report_notes]
        lines.append("")
    lines += ["## Run directories", ""]
    body = [
        (f"`{i.label}`", "—" if i.run == NO_RUN else str(i.run), f"`{i.path}`") for label in infos for i in infos[label]
    ]
    lines.append(markdown_table(("Entry", "Run", "Directory"), body))
    return lines
