"""The event-level table of a report: event recall, lead and false alarms per method (docs/method.md D9.12)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from gaft.evaluation.evaluations import Evaluations
from gaft.evaluation.report.cells import markdown_table, num, pm
from gaft.evaluation.report.tables import entry_name, stats_by_metric

EVENT_TABLE_COLUMNS = (
    "kind", "method", "name", "event_recall_mean", "event_recall_sd", "mean_lead_frames_mean", "mean_lead_frames_sd",
    "false_alarms_per_1k_mean", "false_alarms_per_1k_sd", "sd_over", "n_runs", "n_repetitions", "events_per_direction",
)  # fmt: skip


def event_table(evaluations: Evaluations, labels: Sequence[str],
                backbones: Mapping[str, str] | None = None) -> list[dict]:
    """Rows of the event-level table: event recall, lead and false alarms per 1,000 frames (mean ± SD of run means).

    An entry whose run directories hold no event-level values (features without sequences, or results
    written before the event columns) gets empty cells; ``events_per_direction`` is the mean number of
    held-out failure sequences per evaluation.
    """
    metrics = ("event_recall", "mean_lead_frames", "false_alarms_per_1k")
    stats = stats_by_metric(evaluations, metrics)
    rows: list[dict[str, Any]] = []
    for label in labels:
        s = {m: stats[m].row(label) for m in metrics}
        events = evaluations.metrics["events"][evaluations.label == label]
        known = events[~np.isnan(events)]
        rows.append(
            {
                "kind": "method",
                "method": label,
                "name": entry_name(label, backbones),
                **{f"{m}_{k}": s[m][k] for m in metrics for k in ("mean", "sd")},
                "sd_over": s["event_recall"]["sd_over"],
                "n_runs": s["event_recall"]["n_runs"],
                "n_repetitions": s["event_recall"]["n_repetitions"],
                "events_per_direction": float(np.mean(known)) if known.size else None,
            }
        )
    return rows


def event_table_markdown(rows: Sequence[dict]) -> str:
    header = ("Method", "Event recall", "Lead (frames)", "False alarms / 1k frames", "Events per direction",
              "Runs × reps")  # fmt: skip
    body = [
        (
            r["name"],
            pm(r.get("event_recall_mean"), r.get("event_recall_sd"), 3),
            pm(r.get("mean_lead_frames_mean"), r.get("mean_lead_frames_sd"), 1),
            pm(r.get("false_alarms_per_1k_mean"), r.get("false_alarms_per_1k_sd"), 2),
            num(r.get("events_per_direction"), 1),
            f"{r['n_runs']} × {r['n_repetitions']}",
        )
        for r in rows
    ]
    return markdown_table(header, body)
