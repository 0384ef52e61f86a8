"""Where the deployable probe's threshold goes, given held-out scores: an F_β optimum or a false-alarm budget.

Both rules take the held-out scores of originals (each scored by a probe that never saw it; see
:mod:`gaft.evaluation.deploy_probe` for how they are made) and return a threshold on the logit, alarm
when ``logit ≥ threshold``, with what the rule measured there (docs/method.md D9.13, D9.15):

- :func:`fbeta_rule`: the F_β-optimal threshold (the protocol's rule, D9.5: candidates the distinct
  scores, ties to the higher threshold).
- :func:`false_alarm_rule`: the threshold that keeps alarm **onsets** on held-out normal sequences at or
  under ``X`` per 1,000 normal frames under the temporal alarm rule ``k/n`` the detector will run with
  (:mod:`gaft.evaluation.events`). Onsets are not monotone in the threshold (raising it can split one
  long alarm into two), so the threshold is the lowest candidate from which every higher candidate keeps
  the budget too: a small upward drift of the deployed scores never breaks it. Candidates are the
  distinct held-out scores (positives' too) and one value above the highest.

:func:`measured` reports, at a threshold, the frame counts, the share of held-out normal frames in alarm
(what the deployed detector should show on new normal frames) and the event metrics (event recall,
mean lead, false alarms per 1k) under ``k/n``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from gaft.errors import UserError
from gaft.evaluation.events import alarm_onsets, evaluate_events, parse_alarm, temporal_alarm, time_order
from gaft.evaluation.metrics import best_threshold, confusion


class ThresholdRuleError(UserError, ValueError):
    """A threshold rule that cannot be applied to these scores (no normal frames, a negative budget, ...)."""


def _clean(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


def measured(scores: np.ndarray, label: np.ndarray, sequence: np.ndarray, threshold: float, beta: float,
             alarm: tuple[int, int] = (1, 1)) -> dict[str, Any]:
    """What the held-out originals show at ``threshold``: F_β and counts per frame, events under ``alarm``."""
    c = confusion(scores, label, threshold)
    above = np.asarray(scores) >= threshold
    normals = int((np.asarray(label) == 0).sum())
    events = evaluate_events(above, label, sequence, k=alarm[0], n=alarm[1], names=False)
    return {
        "f2": float(c.fbeta(beta)), "recall": float(c.recall()), "precision": float(c.precision()),
        "tp": int(c.tp), "fp": int(c.fp), "fn": int(c.fn), "tn": int(c.tn),
        "normal_alarm_rate": float(c.fp) / normals if normals else None,  # frames at or above, per normal frame
        "alarm": f"{alarm[0]}/{alarm[1]}",
        "events": events.events, "event_recall": _clean(events.event_recall),
        "mean_lead_frames": _clean(events.mean_lead_frames),
        "normal_frames": events.normal_frames, "normal_sequences": events.normal_sequences,
        "false_alarms": events.false_alarms, "false_alarms_per_1k": _clean(events.false_alarms_per_1k),
        "alarm_frame_rate": _clean(events.alarm_frame_rate),
    }


def fbeta_rule(scores: np.ndarray, label: np.ndarray, beta: float) -> float:
    """The F_β-optimal threshold over ``scores`` (ties to the higher threshold)."""
    threshold, _ = best_threshold(np.asarray(scores, dtype=np.float64), np.asarray(label), beta=beta)
    return float(threshold)


def onset_rates(scores: np.ndarray, sequence: np.ndarray, candidates: np.ndarray, alarm: tuple[int, int]
                ) -> np.ndarray:
    """Alarm onsets per 1,000 frames of normal frames ``scores [N]`` at each threshold of ``candidates [C]``.

    ``sequence [N]`` groups the frames (input order inside a sequence, as :func:`time_order` puts them).
    """
    order, code = time_order(np.asarray(sequence))
    s = np.asarray(scores, dtype=np.float64)[order]
    rates = np.empty(len(candidates))
    for i, cut in enumerate(candidates):  # C vectorised passes over the N frames
        on = temporal_alarm(s >= cut, alarm[0], alarm[1], code)
        rates[i] = 1000.0 * alarm_onsets(on, code).sum() / len(s)
    return rates


def false_alarm_rule(scores: np.ndarray, label: np.ndarray, sequence: np.ndarray, per_1k: float,
                     alarm: tuple[int, int] = (1, 1)) -> float:
    """The lowest threshold from which on onsets on normal frames stay ≤ ``per_1k`` per 1,000 (see the module doc).

    Args:
        scores, label, sequence: ``[N]`` held-out originals (normals: label 0, grouped by sequence).
        per_1k: the budget, alarm onsets per 1,000 normal frames (≥ 0).
        alarm: the temporal rule ``(k, n)`` the detector runs with.
    """
    alarm = parse_alarm(alarm)
    if not (isinstance(per_1k, int | float) and math.isfinite(per_1k) and per_1k >= 0):
        raise ThresholdRuleError(f"--false_alarms_per_1k must be a finite number >= 0, got {per_1k!r}")
    scores, label = np.asarray(scores, dtype=np.float64), np.asarray(label)
    normal = label == 0
    if not normal.any():
        raise ThresholdRuleError("threshold_by false_alarms: the held-out rows hold no normal frame to count "
                                 "false alarms on")
    top = float(scores.max())
    candidates = np.append(np.unique(scores), np.nextafter(top, math.inf))  # ascending; the last alarms never
    rates = onset_rates(scores[normal], np.asarray(sequence)[normal], candidates, alarm)
    broken = np.flatnonzero(rates > per_1k)
    return float(candidates[0] if not len(broken) else candidates[broken[-1] + 1])
