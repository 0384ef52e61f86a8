import numpy as np
import pytest
import torch
from sklearn.metrics import fbeta_score, precision_score, recall_score
from torchmetrics.classification import BinaryFBetaScore

from gaft.evaluation.metrics import (
    always_positive_fbeta,
    best_threshold,
    confusion,
    fbeta,
    precision,
    recall,
    stratified_random_fbeta,
)


def _brute_counts(scores, labels, t):
    pred = scores >= t
    return (
        int((pred & labels).sum()),
        int((pred & ~labels).sum()),
        int((~pred & labels).sum()),
        int((~pred & ~labels).sum()),
    )


def test_fbeta_recall_precision_agree_with_sklearn_and_torchmetrics():
    rng = np.random.default_rng(0)
    for trial in range(20):
        labels = rng.random(60) < 0.15
        scores = np.round(rng.random(60), 2)  # ties on purpose
        t = float(np.quantile(scores, rng.uniform(0.3, 0.99)))
        c = confusion(scores, labels, t)
        pred = (scores >= t).astype(int)
        expected = fbeta_score(labels, pred, beta=2.0, zero_division=0)
        assert float(c.fbeta(2.0)) == pytest.approx(expected, abs=1e-12)
        assert float(c.recall()) == pytest.approx(recall_score(labels, pred, zero_division=0), abs=1e-12)
        assert float(c.precision()) == pytest.approx(precision_score(labels, pred, zero_division=0), abs=1e-12)
        tm = BinaryFBetaScore(beta=2.0)(torch.tensor(pred), torch.tensor(labels.astype(int)))
        assert float(c.fbeta(2.0)) == pytest.approx(float(tm), abs=1e-6)
        if trial == 0:
            assert float(c.fbeta(1.0)) == pytest.approx(fbeta_score(labels, pred, beta=1.0, zero_division=0))


def test_zero_conventions():
    assert fbeta(0, 0, 5) == 0.0 and precision(0, 0) == 0.0 and recall(0, 0) == 0.0
    assert fbeta(3, 0, 0) == pytest.approx(1.0)
    assert fbeta(1, 1, 1, beta=2.0) == pytest.approx(5 / (5 + 4 + 1))


def test_confusion_is_vectorised_over_sets_and_thresholds_with_padding():
    rng = np.random.default_rng(1)
    scores = np.round(rng.normal(size=(4, 30)), 1)
    labels = rng.random((4, 30)) < 0.3
    lengths = [30, 12, 25, 1]
    valid = np.arange(30)[None] < np.array(lengths)[:, None]
    thresholds = np.stack([np.array([-1.0, 0.0, 0.3, 2.0]) + i * 0.1 for i in range(4)])  # [4, 4]
    c = confusion(scores, labels, thresholds, valid)
    assert c.tp.shape == (4, 4)
    for i, n in enumerate(lengths):
        for j, t in enumerate(thresholds[i]):
            assert (c.tp[i, j], c.fp[i, j], c.fn[i, j], c.tn[i, j]) == _brute_counts(scores[i, :n], labels[i, :n], t)


def test_best_threshold_is_the_f2_optimum_over_unique_scores():
    rng = np.random.default_rng(2)
    scores = np.round(rng.normal(size=(6, 40)), 1)
    labels = rng.random((6, 40)) < 0.25
    thr, f = best_threshold(scores, labels, beta=2.0)
    for i in range(6):
        candidates = np.unique(scores[i])
        values = np.array([fbeta(*_brute_counts(scores[i], labels[i], t)[:3]) for t in candidates])
        best = values.max()
        assert f[i] == pytest.approx(best)
        assert thr[i] == candidates[values == best].max()  # ties go to the higher threshold


def test_best_threshold_ties_take_the_higher_threshold_and_padding_is_ignored():
    # t = 0.9 predicts {0.9}: TP 1, FN 1 → F2 = 5/(5+4) = 0.556; t = 0.5 predicts all three: TP 2, FP 1 → 10/11
    scores = np.array([[0.9, 0.5, 0.5, -7.0]])
    labels = np.array([[1, 1, 0, 1]])
    valid = np.array([[True, True, True, False]])
    thr, f = best_threshold(scores, labels, valid)
    assert thr[0] == 0.5 and f[0] == pytest.approx(10 / 11)
    # equal F at two thresholds: the higher one wins
    thr, f = best_threshold(np.array([3.0, 2.0, 1.0, 0.0]), np.array([1, 0, 0, 0]))
    assert thr == 3.0 and f == pytest.approx(1.0)


def test_trivial_references():
    pi = 1 / 24
    assert stratified_random_fbeta(pi) == pi
    assert always_positive_fbeta(pi) == pytest.approx(5 * pi / (4 * pi + 1))
    assert always_positive_fbeta(pi) == pytest.approx(0.17857, abs=1e-5)  # docs/method.md §9.6: ≈ 0.179 at 1:23
    # always-hazard through the counts: every test frame predicted positive
    labels = np.array([1] * 5 + [0] * 115)
    c = confusion(np.zeros(120), labels, 0.0)
    assert float(c.fbeta()) == pytest.approx(always_positive_fbeta(5 / 120))
    # stratified random: F2 at the expected counts (TP = πP, FP = πN, FN = (1 − π)P) is π
    P, N = 5.0, 115.0
    p = P / (P + N)
    assert float(fbeta(p * P, p * N, (1 - p) * P)) == pytest.approx(p)
