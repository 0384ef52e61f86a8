"""Repeated leave-one-scenario-out splits (docs/method.md §9): one generator for every method.

A split depends only on the frames of the hazard set and on (protocol seed, repetition, direction),
never on a method or on the order in which a feature file lists its rows: the normal partition is
drawn over the *sorted* normal frame ids, and inner folds are assigned to groups sorted by source id.

Repetition r draws a partition of the original normal frames into K parts (K = number of scenarios).
Direction k (held-out scenario ``scenarios[k]``):

- test  = original positives of scenario k + normal part k (originals only);
- train = positives of the other scenarios, originals and variants, + the other normal parts.

Inside the training set, a grouped stratified K-fold (group = source frame, so a frame and its
variants never split) gives the inner folds used to choose the threshold.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from gaft.errors import UserError
from gaft.evaluation.features import FeatureTable

NORMAL_SPLIT_MODES = ("frame", "sequence")
_PARTITION_STREAM = 0  # domain separation of the seeded streams
_FOLD_STREAM = 1


class SplitError(UserError, ValueError):
    """The hazard set cannot be split as asked (too few scenarios, groups or sequences)."""


@dataclass(frozen=True)
class Split:
    """One (repetition, direction) of the protocol, as row indices into the feature table."""

    repetition: int
    direction: int
    heldout: str  # held-out scenario
    train: np.ndarray  # [n_train] row indices (ascending), originals and variants
    test: np.ndarray  # [n_test] row indices (ascending), originals only
    fold: np.ndarray  # [n_train] inner fold of each training row
    split_id: str  # short hash of the sorted test frame ids and train source ids


def _uniform_permutation(rng: np.random.Generator, n: int) -> np.ndarray:
    # argsort of uniform floats: relies only on the bit stream, which numpy keeps stable across versions
    return np.argsort(rng.random(n), kind="stable")


def grouped_stratified_folds(
    labels: np.ndarray, groups: np.ndarray, folds: int, rng: np.random.Generator
) -> np.ndarray:
    """Fold of each row such that a group never spans folds and each class is spread evenly.

    Groups must be label-pure (a source frame and its variants share the label). Per class, groups
    are shuffled, stably sorted by size (largest first) and dealt round-robin to the folds from a
    random starting fold, so the fold sizes of a class differ by at most one group. This is the
    purpose of scikit-learn's ``StratifiedGroupKFold`` for label-pure groups, vectorised: the
    scikit-learn version costs about 0.75 s per LOSO direction on the paper's set, far more than the
    probes it serves.

    Args:
        labels: [n] 0/1 labels.
        groups: [n] group key of each row (any sortable dtype).
        folds: number of folds.
        rng: source of the shuffle.

    Returns:
        [n] int fold index in ``range(folds)``.
    """
    keys, inverse = np.unique(groups, return_inverse=True)  # keys sorted: independent of row order
    n_groups = len(keys)
    label_sum = np.bincount(inverse, weights=labels, minlength=n_groups)
    size = np.bincount(inverse, minlength=n_groups)
    group_label = (label_sum > 0).astype(int)
    if not np.array_equal(label_sum, group_label * size):
        raise SplitError("inner CV groups must be label-pure (a source frame and its variants share one label)")
    group_fold = np.empty(n_groups, dtype=np.int64)
    for cls in (0, 1):  # two classes, not a loop over folds or rows
        members = np.flatnonzero(group_label == cls)
        if len(members) < folds:
            raise SplitError(
                f"inner CV needs at least {folds} source frames of class {cls} for {folds} folds, "
                f"the training set has {len(members)}"
            )
        shuffled = members[_uniform_permutation(rng, len(members))]
        dealt = shuffled[np.argsort(-size[shuffled], kind="stable")]
        offset = int(rng.random() * folds)
        group_fold[dealt] = (np.arange(len(dealt)) + offset) % folds
    return group_fold[inverse]


def _short_hash(*parts: np.ndarray) -> str:
    h = hashlib.sha1()
    for part in parts:
        h.update("\x1f".join(np.sort(part).tolist()).encode())
        h.update(b"\x1e")
    return h.hexdigest()[:12]


class LosoSplitter:
    """All splits of the repeated-LOSO protocol over one hazard set.

    Args:
        table: the feature table (only its frame columns are used).
        seed: protocol seed.
        folds: inner CV folds.
        normal_split_by: ``frame`` (default) or ``sequence`` (whole normal sequences go to one part).
    """

    def __init__(self, table: FeatureTable, seed: int = 0, folds: int = 5, normal_split_by: str = "frame") -> None:
        if normal_split_by not in NORMAL_SPLIT_MODES:
            raise SplitError(f"normal_split_by must be one of {NORMAL_SPLIT_MODES}, got {normal_split_by!r}")
        if folds < 2:
            raise SplitError(f"folds must be at least 2, got {folds}")
        self.table = table
        self.seed = int(seed)
        self.folds = int(folds)
        self.normal_split_by = normal_split_by
        self.scenarios = table.scenarios
        if len(self.scenarios) < 2:
            raise SplitError(f"LOSO needs at least two scenarios, found {self.scenarios}")
        orig = ~table.is_augmented
        normal_rows = np.flatnonzero(orig & (table.label == 0))
        self._normal_rows = normal_rows[np.argsort(table.frame_id[normal_rows], kind="stable")]  # by frame id
        if len(self._normal_rows) < self.k:
            raise SplitError(f"{len(self._normal_rows)} normal frames cannot fill {self.k} parts")
        if normal_split_by == "sequence":
            if table.sequence is None:
                raise SplitError("normal_split_by='sequence' needs the feature file's optional key 'sequence'")
            self._normal_seq = np.unique(table.sequence[self._normal_rows], return_inverse=True)
            if len(self._normal_seq[0]) < self.k:
                raise SplitError(
                    f"normal_split_by='sequence': {len(self._normal_seq[0])} normal sequences cannot fill "
                    f"{self.k} parts"
                )
        pos = table.label == 1
        self._pos_rows = [np.flatnonzero(pos & (table.scenario == s)) for s in self.scenarios]  # with variants
        self._pos_orig_rows = [r[orig[r]] for r in self._pos_rows]

    @property
    def k(self) -> int:
        """Number of scenarios = directions = normal parts."""
        return len(self.scenarios)

    def _rng(self, repetition: int, stream: int, direction: int = 0) -> np.random.Generator:
        return np.random.default_rng([self.seed, int(repetition), stream, int(direction)])

    def normal_parts(self, repetition: int) -> np.ndarray:
        """Part index of each original normal frame, aligned with the normals sorted by frame id → [n_normal]."""
        rng = self._rng(repetition, _PARTITION_STREAM)
        n, k = len(self._normal_rows), self.k
        if self.normal_split_by == "frame":
            part = np.empty(n, dtype=np.int64)
            part[_uniform_permutation(rng, n)] = (np.arange(n) * k) // n  # sizes differ by at most one
            return part
        names, seq_of = self._normal_seq
        size = np.bincount(seq_of, minlength=len(names))
        order = _uniform_permutation(rng, len(names))
        start = np.concatenate([[0], np.cumsum(size[order])[:-1]])
        seq_part = np.empty(len(names), dtype=np.int64)
        # a sequence goes to the part in which its middle frame falls, in the shuffled order
        seq_part[order] = np.minimum((k * (start + size[order] / 2.0)) // n, k - 1).astype(np.int64)
        if len(np.unique(seq_part)) < k:
            raise SplitError(
                f"repetition {repetition}: normal sequences left a part empty; use normal_split_by='frame'"
            )
        return seq_part[seq_of]

    def splits(self, repetition: int) -> list[Split]:
        """The K directions of one repetition."""
        part = self.normal_parts(repetition)
        return [self._split(repetition, k, part) for k in range(self.k)]

    def split(self, repetition: int, direction: int) -> Split:
        return self._split(repetition, direction, self.normal_parts(repetition))

    def _split(self, repetition: int, direction: int, part: np.ndarray) -> Split:
        t = self.table
        others = [r for j, r in enumerate(self._pos_rows) if j != direction]
        train = np.sort(np.concatenate([*others, self._normal_rows[part != direction]]))
        test = np.sort(np.concatenate([self._pos_orig_rows[direction], self._normal_rows[part == direction]]))
        fold = grouped_stratified_folds(
            t.label[train], t.source[train], self.folds, self._rng(repetition, _FOLD_STREAM, direction)
        )
        split_id = _short_hash(t.frame_id[test], np.unique(t.source[train]))
        return Split(
            repetition=int(repetition),
            direction=int(direction),
            heldout=self.scenarios[direction],
            train=train,
            test=test,
            fold=fold,
            split_id=split_id,
        )
