"""Statistics of evaluations (docs/method.md §11): run and method summaries, paired ΔF2, hierarchical bootstrap.

Pure functions of an :class:`~gaft.evaluation.evaluations.Evaluations` table (or of plain arrays);
reading run directories is :mod:`gaft.evaluation.runs`' job.

Aggregation follows the paper: a repetition's score is the mean over its directions; a run is
summarised by the mean and SD over its repetitions; a method by the mean and SD of its run means and
by the within-run SD averaged over runs. Paired differences match evaluations on
(run, repetition, direction) and refuse pairs whose splits differ.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from gaft.errors import UserError
from gaft.evaluation.evaluations import NO_RUN, Evaluations


class PairingError(UserError, ValueError):
    """Two methods' evaluations cannot be paired on (run, repetition, direction)."""


# grouped reductions -------------------------------------------------------------------------------


def _factorize(*columns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Group rows by the given columns: (first row index of each group [g], group of each row [n])."""
    codes = np.stack([np.unique(c, return_inverse=True)[1].reshape(-1) for c in columns], axis=1)  # [n, k]
    _, first, inverse = np.unique(codes, axis=0, return_index=True, return_inverse=True)
    return first, inverse.reshape(-1)


def _group_nanmean(values: np.ndarray, groups: np.ndarray, n_groups: int) -> np.ndarray:
    finite = np.isfinite(values)
    total = np.bincount(groups, weights=np.where(finite, values, 0.0), minlength=n_groups)
    count = np.bincount(groups, weights=finite.astype(float), minlength=n_groups)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def group_mean_sd(
    values: np.ndarray, groups: np.ndarray, n_groups: int, ddof: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """Mean and SD (``ddof``) of the finite ``values`` [n] of each group; ``groups`` [n] in ``0 .. n_groups-1``.

    Returns ([n_groups] means, [n_groups] SDs): NaN for a group without finite values, and its SD NaN
    with fewer than ``ddof + 1`` of them.
    """
    finite = np.isfinite(values)
    mean = _group_nanmean(values, groups, n_groups)
    squares = np.where(finite, (values - mean[groups]) ** 2, 0.0)
    total = np.bincount(groups, weights=squares, minlength=n_groups)
    count = np.bincount(groups, weights=finite.astype(float), minlength=n_groups)
    with np.errstate(invalid="ignore", divide="ignore"):
        return mean, np.where(count > ddof, np.sqrt(total / np.maximum(count - ddof, 1)), np.nan)


def repetition_mean_sd(values: np.ndarray, repetition: np.ndarray, ddof: int = 1) -> tuple[float, float]:
    """Mean and SD (``ddof``) over repetitions of one run's repetition scores.

    ``values`` [n] holds one number per evaluation (e.g. the F2 of each direction) and ``repetition`` [n]
    its repetition; a repetition's score is the mean of its finite values. The SD is NaN with fewer than
    ``ddof + 1`` repetitions. This is the reduction :func:`run_stats` applies to every run at once.
    """
    first, groups = _factorize(np.asarray(repetition))
    scores = _group_nanmean(np.asarray(values, dtype=np.float64), groups, first.size)  # [reps]
    mean, sd = group_mean_sd(scores, np.zeros(first.size, dtype=np.int64), 1, ddof)
    return float(mean[0]), float(sd[0])


@dataclass(frozen=True)
class RepetitionScores:
    """One score per (entry, run, repetition): the mean over that repetition's directions."""

    label: np.ndarray  # [m] str
    run: np.ndarray  # [m] int64
    repetition: np.ndarray  # [m] int64
    score: np.ndarray  # [m] float64


@dataclass(frozen=True)
class RunStats:
    """Per (entry, run): mean and SD over repetition scores."""

    label: np.ndarray  # [r] str
    run: np.ndarray  # [r] int64
    mean: np.ndarray  # [r]
    sd: np.ndarray  # [r], NaN with fewer than ddof + 1 repetitions
    n_repetitions: np.ndarray  # [r] int64


@dataclass(frozen=True)
class MethodStats:
    """Per entry: mean and SD of run means, within-run SD averaged over runs.

    For an entry with a single run (the frozen backbone has none) the SD of run means is undefined
    and the reported ``sd`` falls back to the SD over its repetitions, as in the paper's Table 3.
    """

    label: np.ndarray  # [e] str
    mean: np.ndarray  # [e] mean of run means
    sd_between: np.ndarray  # [e] SD of run means (NaN with one run)
    sd_within: np.ndarray  # [e] SD over repetitions, averaged over runs
    n_runs: np.ndarray  # [e] int64
    n_repetitions: np.ndarray  # [e] int64, repetitions per run (the smallest, if they differ)

    @property
    def sd(self) -> np.ndarray:
        """SD to report beside the mean: between runs where there are several, else within the run."""
        return np.where(self.n_runs >= 2, self.sd_between, self.sd_within)

    @property
    def sd_over(self) -> np.ndarray:
        """What ``sd`` is taken over: "runs" or "repetitions"."""
        return np.where(self.n_runs >= 2, "runs", "repetitions")

    def row(self, label: str) -> dict[str, Any]:
        """The statistics of one entry as a plain dict."""
        hits = np.flatnonzero(self.label == label)
        if hits.size == 0:
            raise KeyError(f"no statistics for {label!r}; known: {', '.join(map(str, self.label))}")
        i = int(hits[0])
        return {
            "label": label,
            "mean": float(self.mean[i]),
            "sd": float(self.sd[i]),
            "sd_over": str(self.sd_over[i]),
            "sd_between": float(self.sd_between[i]),
            "sd_within": float(self.sd_within[i]),
            "n_runs": int(self.n_runs[i]),
            "n_repetitions": int(self.n_repetitions[i]),
        }


def repetition_scores(evaluations: Evaluations, metric: str = "f2") -> RepetitionScores:
    """Mean of ``metric`` over the directions of each (entry, run, repetition); NaNs are skipped."""
    ev = evaluations
    first, groups = _factorize(ev.label, ev.run, ev.repetition)
    score = _group_nanmean(ev.metrics[metric], groups, first.size)
    return RepetitionScores(label=ev.label[first], run=ev.run[first], repetition=ev.repetition[first], score=score)


def run_stats(scores: RepetitionScores, ddof: int = 1) -> RunStats:
    """Mean and SD (``ddof``) over the repetitions of each (entry, run)."""
    first, groups = _factorize(scores.label, scores.run)
    n = first.size
    mean, sd = group_mean_sd(scores.score, groups, n, ddof)
    return RunStats(
        label=scores.label[first],
        run=scores.run[first],
        mean=mean,
        sd=sd,
        n_repetitions=np.bincount(groups, minlength=n).astype(np.int64),
    )


def method_stats(runs: RunStats, ddof: int = 1) -> MethodStats:
    """Mean and SD of run means, and the mean within-run SD, of each entry."""
    first, groups = _factorize(runs.label)
    n = first.size
    min_reps = np.full(n, np.iinfo(np.int64).max)
    np.minimum.at(min_reps, groups, runs.n_repetitions)
    mean, sd_between = group_mean_sd(runs.mean, groups, n, ddof)
    return MethodStats(
        label=runs.label[first],
        mean=mean,
        sd_between=sd_between,
        sd_within=_group_nanmean(runs.sd, groups, n),
        n_runs=np.bincount(groups, minlength=n).astype(np.int64),
        n_repetitions=min_reps,
    )


def run_and_method_stats(evaluations: Evaluations, metric: str = "f2", ddof: int = 1) -> tuple[RunStats, MethodStats]:
    """Run and method statistics of one metric: :func:`run_stats` and :func:`method_stats` of its repetition scores."""
    runs = run_stats(repetition_scores(evaluations, metric), ddof)
    return runs, method_stats(runs, ddof)


# pairing ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PairedDifferences:
    """Differences ``metric(a) - metric(b)`` of evaluations paired on (run, repetition, direction)."""

    a: str
    b: str
    metric: str
    run: np.ndarray  # [n] int64, run of the pair (NO_RUN when neither side has runs)
    repetition: np.ndarray  # [n] int64
    direction: np.ndarray  # [n] str
    delta: np.ndarray  # [n] float64

    def run_means(self) -> tuple[np.ndarray, np.ndarray]:
        """(runs [g], mean difference over each run's paired evaluations [g])."""
        first, groups = _factorize(self.run)
        return self.run[first], _group_nanmean(self.delta, groups, first.size)

    @property
    def estimate(self) -> float:
        """Mean over runs of the runs' mean differences (the statistic the bootstrap resamples)."""
        return float(np.mean(self.run_means()[1]))


def _describe(run: int, repetition: int, direction: str) -> str:
    run_text = "null" if run == NO_RUN else str(run)
    return f"run {run_text}, repetition {repetition}, direction {direction!r}"


def paired_differences(evaluations: Evaluations, a: str, b: str, metric: str = "f2") -> PairedDifferences:
    """Pair the evaluations of entries ``a`` and ``b`` and return ``metric(a) - metric(b)``.

    Pairs match on (run, repetition, direction). An entry without runs (the frozen backbone) pairs
    with every run of the other. Every evaluation must find its partner, and partners must share their
    ``split_id``; otherwise :class:`PairingError` names the entry, run, repetition and direction.
    """
    ev_a, ev_b = evaluations.of(a), evaluations.of(b)
    runs_a, runs_b = np.unique(ev_a.run), np.unique(ev_b.run)
    a_runless, b_runless = bool((runs_a == NO_RUN).all()), bool((runs_b == NO_RUN).all())
    if b_runless and not a_runless:
        ev_b = _broadcast_runs(ev_b, runs_a)
    elif a_runless and not b_runless:
        ev_a = _broadcast_runs(ev_a, runs_b)
    n_a = len(ev_a)
    first, groups = _factorize(
        np.concatenate([ev_a.run, ev_b.run]),
        np.concatenate([ev_a.repetition, ev_b.repetition]),
        np.concatenate([ev_a.direction, ev_b.direction]),
    )
    key_a, key_b = groups[:n_a], groups[n_a:]  # [n_a], [n_b] pair key of each row
    in_b = np.isin(key_a, key_b)
    in_a = np.isin(key_b, key_a)
    for side, other, ev, present in ((a, b, ev_a, in_b), (b, a, ev_b, in_a)):
        if not present.all():
            lost = np.flatnonzero(~present)
            i = int(lost[0])
            raise PairingError(
                f"cannot pair {a!r} with {b!r}: {lost.size} evaluation(s) of {side!r} have no partner in "
                f"{other!r}, e.g. {_describe(int(ev.run[i]), int(ev.repetition[i]), str(ev.direction[i]))}"
            )
    order_a, order_b = np.argsort(key_a, kind="stable"), np.argsort(key_b, kind="stable")
    if not np.array_equal(key_a[order_a], key_b[order_b]):
        raise PairingError(f"cannot pair {a!r} with {b!r}: an evaluation appears more than once on one side")
    ev_a, ev_b = ev_a.select(order_a), ev_b.select(order_b)
    mismatch = np.flatnonzero(ev_a.split_id != ev_b.split_id)
    if mismatch.size:
        i = int(mismatch[0])
        where = _describe(int(ev_a.run[i]), int(ev_a.repetition[i]), str(ev_a.direction[i]))
        raise PairingError(
            f"cannot pair {a!r} with {b!r}: {mismatch.size} evaluation(s) have different splits, e.g. at {where}: "
            f"split_id {ev_a.split_id[i]!r} ({a}) vs {ev_b.split_id[i]!r} ({b}); were both evaluated with the "
            "same protocol seed and data?"
        )
    return PairedDifferences(
        a=a,
        b=b,
        metric=metric,
        run=ev_a.run,
        repetition=ev_a.repetition,
        direction=ev_a.direction,
        delta=ev_a.metrics[metric] - ev_b.metrics[metric],
    )


def _broadcast_runs(ev: Evaluations, runs: np.ndarray) -> Evaluations:
    """Repeat a runless entry's rows once per run of its partner, with those run indices."""
    rows = np.tile(np.arange(len(ev)), runs.size)  # [runs * n]
    return dataclasses.replace(ev.select(rows), run=np.repeat(runs, len(ev)).astype(np.int64))


# hierarchical bootstrap ---------------------------------------------------------------------------


@dataclass(frozen=True)
class BootstrapResult:
    """Point estimate (mean of run means) and percentile interval of the hierarchical bootstrap."""

    estimate: float
    low: float
    high: float
    level: float
    draws: int
    seed: int
    n_runs: int
    n_values: int


def pad_groups(values: np.ndarray, groups: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Arrange ``values`` [n] by group into a zero-padded matrix [g, n_max] and the group sizes [g]."""
    _, inverse = np.unique(groups, return_inverse=True)
    inverse = inverse.reshape(-1)
    order = np.argsort(inverse, kind="stable")
    sorted_groups = inverse[order]
    counts = np.bincount(sorted_groups)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    slot = np.arange(order.size) - starts[sorted_groups]  # position of each value inside its group
    padded = np.zeros((counts.size, int(counts.max())))
    padded[sorted_groups, slot] = values[order]
    return padded, counts


def bootstrap_distribution(
    padded: np.ndarray, counts: np.ndarray, draws: int, rng: np.random.Generator, max_elements: int = 1 << 22
) -> np.ndarray:
    """Hierarchical-bootstrap distribution of the mean of group means, batched over data sets.

    Args:
        padded: [S, G, N] values of S data sets, G groups (runs) each, zero-padded to N per group.
        counts: [S, G] number of real values in each group (≥ 1).
        draws: bootstrap draws per data set.
        rng: the generator all resampling comes from.
        max_elements: memory bound; draws are processed in chunks of about this many gathered values.

    Returns:
        [S, draws]: per draw, groups resampled with replacement, then each drawn group's values
        resampled with replacement, then the mean over drawn groups of their means.
    """
    padded = np.asarray(padded, dtype=np.float64)
    counts = np.asarray(counts, dtype=np.int64)
    n_sets, n_groups, width = padded.shape
    if (counts < 1).any() or (counts > width).any():
        raise ValueError(f"group sizes must lie in [1, {width}], got {counts.min()}..{counts.max()}")
    chunk = max(1, max_elements // max(1, n_sets * n_groups * width))
    sets = np.arange(n_sets)[:, None, None]  # [S, 1, 1]
    slots = np.arange(width)  # [N]
    out = np.empty((n_sets, draws))
    for start in range(0, draws, chunk):
        c = min(chunk, draws - start)
        picked = rng.integers(0, n_groups, size=(n_sets, c, n_groups))  # [S, c, G] drawn groups
        sizes = counts[sets, picked]  # [S, c, G]
        members = (rng.random((n_sets, c, n_groups, width)) * sizes[..., None]).astype(np.int64)  # [S, c, G, N]
        gathered = padded[sets[..., None], picked[..., None], members]  # [S, c, G, N]
        kept = slots < sizes[..., None]  # only the first `size` slots stand for a resample of that group
        group_means = np.where(kept, gathered, 0.0).sum(axis=-1) / sizes  # [S, c, G]
        out[:, start : start + c] = group_means.mean(axis=-1)
    return out


def hierarchical_bootstrap(
    values: np.ndarray, groups: np.ndarray, draws: int = 10_000, seed: int = 0, level: float = 0.95
) -> BootstrapResult:
    """Percentile interval of the mean of group means, resampling groups then values within groups.

    Args:
        values: [n] e.g. paired ΔF2 of each evaluation.
        groups: [n] the run of each value.
        draws: number of bootstrap draws.
        seed: seed of the resampling generator.
        level: coverage of the interval (0.95 → 2.5% and 97.5% percentiles).
    """
    values = np.asarray(values, dtype=np.float64)
    if values.size == 0:
        raise ValueError("hierarchical_bootstrap needs at least one value")
    if not np.isfinite(values).all():
        raise ValueError("hierarchical_bootstrap got non-finite values")
    padded, counts = pad_groups(values, np.asarray(groups))
    estimate = float(np.mean(padded.sum(axis=1) / counts))
    dist = bootstrap_distribution(padded[None], counts[None], draws, np.random.default_rng(seed))[0]
    tail = (1.0 - level) / 2.0
    low, high = np.quantile(dist, [tail, 1.0 - tail])
    return BootstrapResult(
        estimate=estimate,
        low=float(low),
        high=float(high),
        level=level,
        draws=draws,
        seed=seed,
        n_runs=int(counts.size),
        n_values=int(values.size),
    )


def compare(
    evaluations: Evaluations,
    a: str,
    b: str,
    metric: str = "f2",
    draws: int = 10_000,
    seed: int = 0,
    level: float = 0.95,
) -> BootstrapResult:
    """Paired difference of ``a`` vs ``b`` with its hierarchical-bootstrap interval."""
    paired = paired_differences(evaluations, a, b, metric)
    return hierarchical_bootstrap(paired.delta, paired.run, draws=draws, seed=seed, level=level)
