"""``summary.json`` of a repeated-LOSO evaluation: means and SDs over repetitions, counts, references, notes.

:func:`gaft.evaluation.protocol.run_protocol` writes it from the result rows; the report reads it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from gaft.evaluation.features import FeatureTable
from gaft.evaluation.metrics import always_positive_fbeta, stratified_random_fbeta

SUMMARY_METRICS = ("f2", "recall", "precision", "inner_cv_f2", "outer_train_f2", "predicted_positive_rate",
                   "event_recall", "mean_lead_frames", "false_alarms_per_1k")
SUMMARY_PASSTHROUGH = ("group", "setting", "table")  # read by the report when present in the features' meta


def summarise(
    rows: list[dict[str, Any]],
    table: FeatureTable,
    settings: Mapping[str, Any],
    repetitions: int,
    header: Mapping[str, Any],
    notes: list[str],
) -> dict[str, Any]:
    """``summary.json`` content from the result rows of repetitions ``0 .. repetitions-1``."""
    rows = [r for r in rows if r["repetition"] < repetitions]
    reps = sorted({r["repetition"] for r in rows})
    index = {rep: i for i, rep in enumerate(reps)}
    rep_of = np.array([index[r["repetition"]] for r in rows], dtype=np.int64)

    def repetition_scores(name: str) -> np.ndarray:
        # mean over the directions where the value is defined (event columns can be NaN); NaN where none is
        values = np.array([r[name] for r in rows], dtype=np.float64)
        known = ~np.isnan(values)
        count = np.bincount(rep_of, weights=known, minlength=len(reps))
        total = np.bincount(rep_of, weights=np.where(known, values, 0.0), minlength=len(reps))
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)

    def mean_sd(values: np.ndarray) -> dict[str, float | None]:
        values = values[~np.isnan(values)]
        if len(values) == 0:
            return {"mean": None, "sd": None}
        sd = float(np.std(values, ddof=1)) if len(values) > 1 else None
        return {"mean": float(np.mean(values)), "sd": sd}

    totals = np.array([r["tp"] + r["fp"] + r["fn"] + r["tn"] for r in rows], dtype=np.float64)
    positives = np.array([r["tp"] + r["fn"] for r in rows], dtype=np.float64)
    prevalence = float(np.mean(positives / totals)) if rows else math.nan
    beta = float(settings["beta"])
    return {
        **header,
        "protocol": {
            "seed": settings["seed"],
            "repetitions": int(repetitions),
            "folds": settings["folds"],
            "beta": beta,
            "normal_split_by": settings["normal_split_by"],
            "scenarios": list(settings["scenarios"]),
        },
        "repetitions_done": len(reps),
        "counts": table.counts(),
        "metrics": {name: mean_sd(repetition_scores(name)) for name in SUMMARY_METRICS},
        "zero_recall_rate": float(np.mean([r["zero_recall"] for r in rows])) if rows else None,
        "references": {
            "prevalence": prevalence,
            "stratified_random_f2": float(stratified_random_fbeta(prevalence, beta)),
            "always_hazard_f2": float(always_positive_fbeta(prevalence, beta)),
        },
        "notes": notes,
    }


# the protocol -----------------------------------------------------------------------------------


def summary_notes(table: FeatureTable, beta: float, normal_split_by: str, backend: str, k: int) -> list[str]:
    """The notes ``summary.json`` carries: how the numbers were formed, and the features' own notes."""
    notes = [
        f"F_beta with beta={beta:g}; recall is 0 without positives and precision is 0 where a direction "
        "predicts no hazard",
        "mean and SD (ddof=1) over repetition scores; a repetition score is the mean over its "
        f"{k} directions",
        "references use the mean test prevalence over the evaluated directions",
    ]
    if table.sequence is None:
        notes.append("event-level columns (events, event_recall, mean_lead_frames, false_alarms, "
                     "false_alarms_per_1k) are empty: the features have no 'sequence' key")
    else:
        split_note = (" (normal_split_by=frame: a normal sequence is represented by its test frames, whose "
                      "neighbours in that order may lie apart in time)") if normal_split_by == "frame" else ""
        notes.append(
            "event level (1/1 alarm at the probe's threshold, frames in feature-table order): event recall is the "
            "share of the held-out scenario's sequences with a test frame at or above the threshold, lead the "
            "frames from the first such frame to the sequence's last; false alarms are alarm onsets on the test "
            f"normals grouped by sequence, per 1,000 test normal frames{split_note}"
        )
    if backend != "batched":
        notes.append(f"probes trained by the {backend} backend")
    own = table.meta.get("notes")
    return notes + ([str(n) for n in own] if isinstance(own, list) else [])
