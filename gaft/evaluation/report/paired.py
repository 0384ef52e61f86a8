"""Paired ΔF2 of a report: the reference method against every other, hierarchical-bootstrap intervals (§11)."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

from gaft.evaluation import paper
from gaft.evaluation.evaluations import Evaluations
from gaft.evaluation.report.cells import interval, markdown_table
from gaft.evaluation.report.tables import CI_LEVEL, entry_name
from gaft.evaluation.stats import PairingError, compare

PAIRED_COLUMNS = (
    "a", "b", "name_b", "delta_f2", "low", "high", "level", "n_runs", "n_pairs", "draws", "seed",
    "paper_delta_f2", "paper_low", "paper_high", "status",
)  # fmt: skip


def paired_table(
    evaluations: Evaluations,
    reference: str,
    labels: Sequence[str],
    draws: int,
    seed: int,
    notes: list[str],
    progress: Callable[[], None] | None = None,
    backbones: Mapping[str, str] | None = None,
) -> list[dict]:
    """Paired ΔF2 of ``reference`` vs every other entry of ``labels``, with hierarchical-bootstrap intervals."""
    rows: list[dict[str, Any]] = []
    for other in labels:
        if other == reference:
            continue
        known = paper.PAIRED_DELTA_F2.get((reference, other))
        row: dict[str, Any] = {
            "a": reference,
            "b": other,
            "name_b": entry_name(other, backbones),
            "level": CI_LEVEL,
            "draws": draws,
            "seed": seed,
            "paper_delta_f2": known[0] if known else None,
            "paper_low": known[1] if known else None,
            "paper_high": known[2] if known else None,
        }
        try:
            result = compare(evaluations, reference, other, "f2", draws=draws, seed=seed, level=CI_LEVEL)
        except PairingError as err:
            notes.append(f"paired ΔF2 {reference} vs {other} not computed: {err}")
            row["status"] = f"not paired: {err}"
            rows.append(row)
            continue
        row.update(
            delta_f2=result.estimate,
            low=result.low,
            high=result.high,
            n_runs=result.n_runs,
            n_pairs=result.n_values,
            status="ok",
        )
        rows.append(row)
        if progress is not None:
            progress()
    return rows


def paired_markdown(rows: Sequence[dict], reference: str, backbones: Mapping[str, str] | None = None) -> str:
    header = (f"{entry_name(reference, backbones)} vs", "ΔF2 [95% CI]", "Runs", "Paired evaluations",
              "Paper ΔF2 [95% CI]")
    body = []
    for r in rows:
        ours = interval(r.get("delta_f2"), r.get("low"), r.get("high")) if r["status"] == "ok" else "not paired"
        paper_text = interval(r.get("paper_delta_f2"), r.get("paper_low"), r.get("paper_high"))
        body.append((r["name_b"], ours, str(r.get("n_runs", "—")), str(r.get("n_pairs", "—")), paper_text))
    return markdown_table(header, body)
