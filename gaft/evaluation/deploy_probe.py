"""The deployable probe: one Stage-2 probe on the whole hazard set and the threshold it alarms at.

The protocol (:mod:`gaft.evaluation.protocol`) estimates how well a backbone transfers; a robot needs one
probe. :func:`fit_deployable_probe` trains it on every row of the feature table (every scenario's
positives with their variants, every normal) with the protocol's probe settings
(:class:`gaft.heads.probe.ProbeConfig`, docs/method.md §9.2), and chooses its threshold by the protocol's
rule (docs/method.md §9.5, D9.5): probes that did not see a row score it, the F_β-optimal threshold over
the pooled held-out scores of **originals** is taken (candidates: the distinct scores, alarm when
score ≥ threshold, ties to the higher threshold), and that threshold is applied to the logits of the
probe trained on everything. Thresholds are on logits.

Two ways to hold rows out (``threshold_by``):

- ``cv``: grouped stratified ``folds``-fold cross-validation over the whole set, as inside each LOSO
  training set (group = source frame, so a frame and its variants share a fold; D9.4). The fold
  assignment is :func:`gaft.evaluation.splits.grouped_stratified_folds` drawn from
  ``default_rng([seed, 0, 2, 0])`` (stream 2: no protocol split uses it). This threshold is tuned on
  morphologies the probe has seen.
- ``loso`` (default): one probe per scenario k, trained on the positives of every other scenario
  (originals and variants) and on the normals outside part k, scores scenario k's original positives
  and normal part k. The normal parts are the protocol's repetition-0 partition
  (:meth:`gaft.evaluation.splits.LosoSplitter.normal_parts`, with the protocol's ``seed`` and
  ``normal_split_by``): K disjoint parts, so every original normal is scored exactly once, by a probe
  that never saw it, and the pooled scores are exactly the K test sets of repetition 0. The threshold is
  then the honest one for a morphology no probe was trained on — the case the paper is about.

The estimate behind the threshold (``estimate``: F_β, recall, precision and counts on the pooled held-out
originals at the chosen threshold) is measured on the scores the threshold was chosen on, like the
protocol's inner-CV F2, so it is optimistic about the threshold and honest about the held-out rows.

The probe is returned with its standardisation folded into the weights,
``logit(x) = x · weight + bias`` with ``weight = w / σ`` and ``bias = b − μ · weight`` (folded in float64,
stored in float32), which is what a deployed detector computes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gaft.evaluation.features import FeatureTable
from gaft.evaluation.metrics import best_threshold, confusion
from gaft.evaluation.protocol import ProtocolConfig
from gaft.evaluation.splits import LosoSplitter, SplitError, grouped_stratified_folds
from gaft.heads.probe import Probe, fit_probes

THRESHOLD_RULES = ("cv", "loso")
_DEPLOY_FOLD_STREAM = 2  # domain separation from the protocol's partition (0) and fold (1) streams


@dataclass
class DeployableProbe:
    """One probe for deployment, its threshold and the held-out estimate behind it.

    Attributes:
        weight: [D] float32, the standardisation folded in: ``logit(x) = x · weight + bias``.
        bias: the folded bias.
        threshold: alarm when ``logit ≥ threshold``.
        threshold_by: ``cv`` or ``loso``.
        estimate: F_β, recall, precision, counts on the pooled held-out originals at ``threshold`` (and,
            for ``loso``, the same per held-out scenario).
        probe: the fitted probe in standardised form (mean, std, weight, bias), for reference.
        held_out: ``{"rows": [n] row indices, "scores": [n] held-out logits}`` of the scored originals.
    """

    weight: np.ndarray
    bias: float
    threshold: float
    threshold_by: str
    estimate: dict[str, Any]
    probe: Probe
    held_out: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def dim(self) -> int:
        return int(self.weight.shape[0])

    def scores(self, features: np.ndarray) -> np.ndarray:
        """Logits of feature rows ``[N, D]`` → ``[N]`` float32."""
        features = np.asarray(features, dtype=np.float32)
        return (features @ self.weight + np.float32(self.bias)).astype(np.float32)

    def alarms(self, features: np.ndarray) -> np.ndarray:
        """``logit ≥ threshold`` of feature rows ``[N, D]`` → ``[N]`` bool."""
        return self.scores(features) >= self.threshold


def fold_probe(probe: Probe) -> tuple[np.ndarray, float]:
    """``(weight [D] float32, bias)`` with the probe's standardisation folded in (computed in float64)."""
    mean, std = probe.mean.double().cpu().numpy(), probe.std.double().cpu().numpy()
    weight = probe.weight.double().cpu().numpy() / std
    bias = float(probe.bias.double().cpu()) - float(mean @ weight)
    return weight.astype(np.float32), bias


def _held_out_masks(table: FeatureTable, cfg: ProtocolConfig, threshold_by: str):
    """Training mask of each held-out probe ``[M, N]``, the rows each one scores, and their group names."""
    n, orig = len(table), ~table.is_augmented
    if threshold_by == "cv":
        rng = np.random.default_rng([int(cfg.seed), 0, _DEPLOY_FOLD_STREAM, 0])
        fold = grouped_stratified_folds(table.label, table.source, cfg.folds, rng)
        masks = fold[None, :] != np.arange(cfg.folds)[:, None]
        scored = [np.flatnonzero(orig & (fold == f)) for f in range(cfg.folds)]
        return masks, scored, [f"fold {f}" for f in range(cfg.folds)]
    splitter = LosoSplitter(table, seed=cfg.seed, folds=cfg.folds, normal_split_by=cfg.normal_split_by)
    part = splitter.normal_parts(0)  # aligned with the original normals sorted by frame id
    normals = np.flatnonzero(orig & (table.label == 0))
    normals = normals[np.argsort(table.frame_id[normals], kind="stable")]
    masks = np.zeros((splitter.k, n), dtype=bool)
    scored = []
    for k, scenario in enumerate(splitter.scenarios):
        positives = (table.label == 1) & (table.scenario == scenario)
        masks[k] = (table.label == 1) & ~positives
        masks[k, normals[part != k]] = True
        scored.append(np.sort(np.concatenate([np.flatnonzero(positives & orig), normals[part == k]])))
    return masks, scored, list(splitter.scenarios)


def _counts(scores: np.ndarray, labels: np.ndarray, threshold: float, beta: float) -> dict[str, Any]:
    c = confusion(scores, labels, threshold)
    return {"f2": float(c.fbeta(beta)), "recall": float(c.recall()), "precision": float(c.precision()),
            "tp": int(c.tp), "fp": int(c.fp), "fn": int(c.fn), "tn": int(c.tn)}


def fit_deployable_probe(
    table: FeatureTable, config: ProtocolConfig | None = None, threshold_by: str = "loso"
) -> DeployableProbe:
    """Train the deployable probe on every row of ``table`` and choose its threshold (see the module docstring).

    Args:
        table: features of the whole hazard set (originals and variants).
        config: the protocol settings; ``probe``, ``beta``, ``folds``, ``seed``, ``normal_split_by`` and
            ``device`` are used.
        threshold_by: ``loso`` (held-out scenarios) or ``cv`` (grouped stratified folds).

    All probes (the held-out ones and the final one) train in one :func:`gaft.heads.probe.fit_probes` call.
    """
    cfg = ProtocolConfig.coerce(config)
    if threshold_by not in THRESHOLD_RULES:
        raise ValueError(f"threshold_by must be one of {', '.join(THRESHOLD_RULES)}, got {threshold_by!r}")
    masks, scored, names = _held_out_masks(table, cfg, threshold_by)
    empty = [names[i] for i, m in enumerate(masks) if len(np.unique(table.label[m])) < 2]
    if empty:
        raise SplitError(f"threshold_by={threshold_by}: the training rows of {', '.join(empty)} lack a class")
    every = np.ones((1, len(table)), dtype=bool)
    groups = np.arange(len(masks) + 1)  # each probe on its own rows: the held-out ones skip what they never see
    probes = fit_probes(table.features, table.label, np.concatenate([masks, every]), cfg.probe, groups=groups,
                        device=cfg.device)
    rows = scored
    held = np.concatenate([probes.scores(table.features[r])[m].cpu().numpy() for m, r in enumerate(rows)])
    held = held.astype(np.float64)
    held_rows = np.concatenate(rows)
    labels = table.label[held_rows].astype(np.int64)
    threshold, _ = best_threshold(held, labels, beta=cfg.beta)
    threshold = float(threshold)

    estimate: dict[str, Any] = {
        "threshold_by": threshold_by,
        "beta": float(cfg.beta),
        "scored_originals": int(len(held_rows)),
        **_counts(held, labels, threshold, cfg.beta),
    }
    per = []
    start = 0
    for name, r in zip(names, rows):
        s, y = held[start : start + len(r)], labels[start : start + len(r)]
        start += len(r)
        entry = {"held_out": name, "positives": int(y.sum()), "normals": int((y == 0).sum())}
        entry.update(_counts(s, y, threshold, cfg.beta))
        per.append(entry)
    estimate["per_held_out"] = per
    final = probes.probe(len(masks))
    orig = np.flatnonzero(~table.is_augmented)
    train_scores = final.scores(table.features[orig]).cpu().numpy().astype(np.float64)
    estimate["train_f2"] = _counts(train_scores, table.label[orig].astype(np.int64), threshold, cfg.beta)["f2"]
    weight, bias = fold_probe(final)
    return DeployableProbe(
        weight=weight, bias=bias, threshold=threshold, threshold_by=threshold_by, estimate=estimate,
        probe=Probe(mean=final.mean.cpu(), std=final.std.cpu(), weight=final.weight.cpu(), bias=final.bias.cpu()),
        held_out={"rows": held_rows, "scores": held},
    )
