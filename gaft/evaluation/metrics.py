"""Confusion counts, F_β, recall and precision from one implementation, and the F_β-optimal threshold.

Everything is vectorised over leading dimensions: ``scores [..., n]`` are score sets (one per
probe, fold or direction) and ``thresholds [..., T]`` are thresholds for each set. A prediction is
positive when ``score >= threshold``. Sets of different sizes share one padded array through
``valid [..., n]``; padded entries are never counted.

Conventions (those of scikit-learn with ``zero_division=0``): recall is 0 when a set has no
positives, precision is 0 when nothing is predicted positive, and F_β is 0 when TP = 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


@dataclass(frozen=True)
class Counts:
    """Confusion counts, each an int64 array of the same shape."""

    tp: np.ndarray
    fp: np.ndarray
    fn: np.ndarray
    tn: np.ndarray

    def fbeta(self, beta: float = 2.0) -> np.ndarray:
        return fbeta(self.tp, self.fp, self.fn, beta)

    def recall(self) -> np.ndarray:
        return recall(self.tp, self.fn)

    def precision(self) -> np.ndarray:
        return precision(self.tp, self.fp)

    def predicted_positive_rate(self) -> np.ndarray:
        total = self.tp + self.fp + self.fn + self.tn
        return _ratio(self.tp + self.fp, total)


def _ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    num, den = np.asarray(num, dtype=np.float64), np.asarray(den, dtype=np.float64)
    return np.divide(num, den, out=np.zeros(np.broadcast(num, den).shape), where=den > 0)


def fbeta(tp: np.ndarray, fp: np.ndarray, fn: np.ndarray, beta: float = 2.0) -> np.ndarray:
    """F_β = (1 + β²) TP / ((1 + β²) TP + β² FN + FP), 0 when TP = 0."""
    b2 = beta * beta
    tp = np.asarray(tp, dtype=np.float64)
    return _ratio((1.0 + b2) * tp, (1.0 + b2) * tp + b2 * np.asarray(fn) + np.asarray(fp))


def recall(tp: np.ndarray, fn: np.ndarray) -> np.ndarray:
    """TP / (TP + FN), 0 without positives."""
    return _ratio(tp, np.asarray(tp) + np.asarray(fn))


def precision(tp: np.ndarray, fp: np.ndarray) -> np.ndarray:
    """TP / (TP + FP), 0 without predicted positives."""
    return _ratio(tp, np.asarray(tp) + np.asarray(fp))


def _prepare(scores, labels, valid):
    scores = np.asarray(scores, dtype=np.float64)
    labels = np.broadcast_to(np.asarray(labels).astype(bool), scores.shape)
    if valid is None:
        valid = np.ones(scores.shape, dtype=bool)
    valid = np.broadcast_to(np.asarray(valid, dtype=bool), scores.shape)
    if np.isnan(scores[valid]).any():
        raise ValueError("scores contain NaN")
    # padded entries sort below every real score and are never positives
    return np.where(valid, scores, -np.inf), labels & valid, valid


def confusion(scores, labels, thresholds, valid=None) -> Counts:
    """Confusion counts of ``score >= t`` for every threshold of every score set.

    Args:
        scores: [..., n] scores.
        labels: [..., n] (or [n]) 0/1 truth.
        thresholds: [..., T] finite thresholds per set (a scalar or [...] works too: T = 1, squeezed).
        valid: optional [..., n] mask of real entries in padded sets.

    Returns:
        Counts with arrays of shape [..., T] (or [...] for a scalar threshold per set).
    """
    s, pos, valid = _prepare(scores, labels, valid)
    thr = np.asarray(thresholds, dtype=np.float64)
    squeeze = thr.ndim < s.ndim
    if squeeze:
        thr = np.broadcast_to(thr, s.shape[:-1])[..., None]
    thr = np.broadcast_to(thr, (*s.shape[:-1], thr.shape[-1]))
    if not np.isfinite(thr).all():
        raise ValueError("thresholds must be finite")
    order = np.argsort(s, axis=-1, kind="stable")
    s_sorted = np.take_along_axis(s, order, axis=-1)  # ascending
    pos_sorted = np.take_along_axis(pos, order, axis=-1)
    below = torch.searchsorted(
        torch.from_numpy(np.array(s_sorted, order="C")), torch.from_numpy(np.array(thr, order="C")), side="left"
    ).numpy()  # [..., T]: entries with score < t
    cum_pos = np.concatenate([np.zeros((*s.shape[:-1], 1), dtype=np.int64), np.cumsum(pos_sorted, -1)], -1)
    n_pos = cum_pos[..., -1:]
    n_valid = valid.sum(-1, keepdims=True)
    tp = n_pos - np.take_along_axis(cum_pos, below, axis=-1)
    predicted = s.shape[-1] - below  # padded entries are −inf, below every finite threshold
    fp = predicted - tp
    fn = n_pos - tp
    tn = (n_valid - n_pos) - fp
    counts = [a.astype(np.int64) for a in (tp, fp, fn, tn)]
    if squeeze:
        counts = [a[..., 0] for a in counts]
    return Counts(*counts)


def best_threshold(scores, labels, valid=None, beta: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """F_β-optimal threshold of each score set.

    Candidates are the set's unique scores (predict positive when score >= t); among thresholds of
    equal F_β the highest wins.

    Args:
        scores: [..., n]; labels: [..., n] or [n]; valid: optional [..., n] mask of padded sets.

    Returns:
        (threshold [...], fbeta [...]).
    """
    s, pos, valid = _prepare(scores, labels, valid)
    if not valid.any(-1).all():
        raise ValueError("best_threshold: a score set has no entries")
    order = np.argsort(-s, axis=-1, kind="stable")
    s_desc = np.take_along_axis(s, order, axis=-1)
    pos_desc = np.take_along_axis(pos, order, axis=-1)
    tp = np.cumsum(pos_desc, -1)  # predicting the top j+1 entries
    fp = np.arange(1, s.shape[-1] + 1) - tp
    fn = pos.sum(-1, keepdims=True) - tp
    f = fbeta(tp, fp, fn, beta)
    # a cut inside a run of tied scores is not realisable by a threshold; nor is one into padding
    last_of_tie = np.ones(s.shape, dtype=bool)
    last_of_tie[..., :-1] = s_desc[..., :-1] > s_desc[..., 1:]
    realisable = last_of_tie & np.isfinite(s_desc)
    f = np.where(realisable, f, -1.0)
    best = np.argmax(f, axis=-1)[..., None]  # first maximum in descending order = highest threshold
    return np.take_along_axis(s_desc, best, -1)[..., 0], np.take_along_axis(f, best, -1)[..., 0]


def stratified_random_fbeta(prevalence: float | np.ndarray, beta: float = 2.0) -> float | np.ndarray:
    """Expected F_β of predicting positive at random with the test prevalence π: F_β = π (any β)."""
    return prevalence


def always_positive_fbeta(prevalence: float | np.ndarray, beta: float = 2.0) -> float | np.ndarray:
    """F_β of always predicting positive: (1 + β²) π / (β² π + 1); 5π/(4π + 1) for β = 2."""
    b2 = beta * beta
    return (1.0 + b2) * np.asarray(prevalence) / (b2 * np.asarray(prevalence) + 1.0)
