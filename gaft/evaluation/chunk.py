"""One chunk of LOSO repetitions: every probe of its splits trained in one batch, then scored (docs/method.md §9).

For every split: one probe per inner fold scores that fold's held-out originals; the F_β-optimal threshold
is chosen on the pooled out-of-fold scores; the probe refit on the whole outer training set is applied
with that threshold to the test set, whose event-level columns (:func:`event_columns`) are computed
beside the frame-level ones. Pure: nothing is written; :mod:`gaft.evaluation.protocol` runs the chunks
and keeps the files.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from gaft.evaluation.events import evaluate_events, sequence_codes
from gaft.evaluation.features import FeatureTable
from gaft.evaluation.metrics import best_threshold, confusion
from gaft.evaluation.schema import EVENT_COLUMNS
from gaft.evaluation.splits import Split
from gaft.heads.probe import ProbeConfig, fit_probes, fit_probes_sequential


@dataclass
class ChunkOutput:
    rows: list[dict[str, Any]]  # one per (repetition, direction), in order
    test_scores: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]]  # (rep, dir) → (labels, scores)


def _pad(arrays: list[np.ndarray], fill: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Stack 1-D arrays of different lengths → ([S, n_max] padded, [S, n_max] valid)."""
    width = max(len(a) for a in arrays)
    out = np.full((len(arrays), width), fill, dtype=np.float64)
    valid = np.arange(width)[None, :] < np.array([len(a) for a in arrays])[:, None]
    out[valid] = np.concatenate(arrays)
    return out, valid


def event_columns(above: np.ndarray, label: np.ndarray, sequence: np.ndarray | None) -> dict[str, Any]:
    """Event-level columns of one test set (:data:`~gaft.evaluation.schema.EVENT_COLUMNS`).

    ``above`` [n]: the test frame's score reaches the threshold; ``label`` [n]; ``sequence`` [n] (names or
    :func:`~gaft.evaluation.events.sequence_codes`) of the test rows in feature-table order, which is the
    frame order (the table has no timestamps). The alarm is the frame flag (1/1). Every column is NaN when
    the table has no sequences.
    """
    if sequence is None:
        return dict.fromkeys(EVENT_COLUMNS, math.nan)
    report = evaluate_events(above, label, sequence, names=False)
    return {
        "events": report.events,
        "event_recall": report.event_recall,
        "mean_lead_frames": report.mean_lead_frames,
        "false_alarms": report.false_alarms,
        "false_alarms_per_1k": report.false_alarms_per_1k,
    }


def evaluate_chunk(
    table: FeatureTable,
    splits: list[Split],
    folds: int,
    beta: float,
    probe: ProbeConfig,
    backend: str = "batched",
    device: str | None = None,
) -> ChunkOutput:
    """Train every probe of ``splits`` in one batch and score them (pure: writes nothing)."""
    n, per_split = len(table), folds + 1  # probes per split: the inner folds, then the outer refit
    mask = np.zeros((len(splits) * per_split, n), dtype=bool)  # [M, N]
    for i, sp in enumerate(splits):
        base = i * per_split
        mask[base : base + folds, sp.train] = sp.fold[None, :] != np.arange(folds)[:, None]
        mask[base + folds, sp.train] = True
    groups = np.repeat([sp.direction for sp in splits], per_split)
    if backend == "batched":
        probes = fit_probes(table.features, table.label, mask, probe, groups=groups, device=device)
    else:
        probes = fit_probes_sequential(table.features, table.label, mask, probe)
    scores = probes.scores(table.features).cpu().numpy().astype(np.float64)  # [M, N]

    y, aug = table.label.astype(bool), table.is_augmented
    oof, oof_y, test, test_y, fit_s, fit_y = [], [], [], [], [], []
    for i, sp in enumerate(splits):
        base = i * per_split
        orig = ~aug[sp.train]
        rows = sp.train[orig]  # out-of-fold scores only on originals
        oof.append(scores[base + sp.fold[orig], rows])
        oof_y.append(y[rows])
        fit_s.append(scores[base + folds, rows])
        fit_y.append(y[rows])
        test.append(scores[base + folds, sp.test])
        test_y.append(y[sp.test])
    oof_s, oof_valid = _pad(oof)
    threshold, inner_f = best_threshold(oof_s, _pad(oof_y)[0], oof_valid, beta)
    test_s, test_valid = _pad(test)
    c = confusion(test_s, _pad(test_y)[0], threshold, test_valid)
    fit_pad, fit_valid = _pad(fit_s)
    outer_f = confusion(fit_pad, _pad(fit_y)[0], threshold, fit_valid).fbeta(beta)
    f, rec, prec, ppr = c.fbeta(beta), c.recall(), c.precision(), c.predicted_positive_rate()
    codes = sequence_codes(table.sequence) if table.sequence is not None else None

    rows = []
    for i, sp in enumerate(splits):
        rows.append(
            {
                "repetition": sp.repetition,
                "direction": sp.direction,
                "heldout_scenario": sp.heldout,
                "split_id": sp.split_id,
                "threshold": float(threshold[i]),
                "tp": int(c.tp[i]),
                "fp": int(c.fp[i]),
                "fn": int(c.fn[i]),
                "tn": int(c.tn[i]),
                "f2": float(f[i]),
                "recall": float(rec[i]),
                "precision": float(prec[i]),
                "inner_cv_f2": float(inner_f[i]),
                "outer_train_f2": float(outer_f[i]),
                "predicted_positive_rate": float(ppr[i]),
                "zero_recall": int(c.tp[i] == 0),
                **event_columns(test[i] >= threshold[i], test_y[i], None if codes is None else codes[sp.test]),
            }
        )
    test_scores = {(sp.repetition, sp.direction): (test_y[i], test[i]) for i, sp in enumerate(splits)}
    return ChunkOutput(rows=rows, test_scores=test_scores)
