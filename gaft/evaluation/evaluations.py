"""The tidy table of evaluations that statistics and reports work on (docs/method.md §11).

One row per evaluation (run directory × repetition × direction). Every row belongs to an *entry*: a
method, or a method under one ablation setting (``gaft_qkv[beta_kl=0.001]``), and to a run (a Stage-1
seed index; :data:`NO_RUN` for methods without runs such as the frozen backbone). :mod:`gaft.evaluation.runs`
fills it from run directories; :mod:`gaft.evaluation.stats` reduces it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

NO_RUN = -1  # run index of methods evaluated without Stage-1 runs (summary "run": null)


def entry_label(method: str, group: str | None, setting: str | None) -> str:
    """Name of an entry: the method, qualified by its ablation setting when it has one."""
    return method if group is None else f"{method}[{group}={setting}]"


@dataclass(frozen=True)
class RunInfo:
    """One run directory: where it is, what its summary says, and which entry and run it is."""

    path: Path
    summary: dict[str, Any]
    method: str  # canonical method name (aliases resolved)
    run: int  # NO_RUN for methods without runs
    group: str | None  # ablation family of Table 3 ("beta_kl", "rank", "prior", "pooling")
    setting: str | None  # its value ("0.05")
    table: str  # "table1" or "table3"

    @property
    def label(self) -> str:
        """The entry this run belongs to: its method, or method[group=setting] for an ablation."""
        return entry_label(self.method, self.group, self.setting)


@dataclass(frozen=True)
class Evaluations:
    """Tidy table of evaluations: one row per (run directory, repetition, direction).

    Every array has one entry per row; ``runs[source[i]]`` is the run directory of row ``i``.
    """

    label: np.ndarray  # [n] str, entry (method or method[group=setting])
    run: np.ndarray  # [n] int64, NO_RUN for methods without runs
    repetition: np.ndarray  # [n] int64
    direction: np.ndarray  # [n] str
    heldout_scenario: np.ndarray  # [n] str
    split_id: np.ndarray  # [n] str
    metrics: dict[str, np.ndarray]  # name → [n] float64
    source: np.ndarray  # [n] int64 index into runs
    runs: tuple[RunInfo, ...] = field(default=())

    def __len__(self) -> int:
        return int(self.label.shape[0])

    def labels(self) -> list[str]:
        """Entries in order of first appearance."""
        _, first = np.unique(self.label, return_index=True)
        return [str(self.label[i]) for i in np.sort(first)]

    def select(self, mask: np.ndarray) -> Evaluations:
        """The rows where ``mask`` is true (the run list is kept whole)."""
        return Evaluations(
            label=self.label[mask],
            run=self.run[mask],
            repetition=self.repetition[mask],
            direction=self.direction[mask],
            heldout_scenario=self.heldout_scenario[mask],
            split_id=self.split_id[mask],
            metrics={k: v[mask] for k, v in self.metrics.items()},
            source=self.source[mask],
            runs=self.runs,
        )

    def of(self, label: str) -> Evaluations:
        """The rows of one entry; a clear error listing known entries when there are none."""
        mask = self.label == label
        if not mask.any():
            raise KeyError(f"no evaluations of {label!r}; known: {', '.join(self.labels())}")
        return self.select(mask)

    def infos(self, label: str) -> list[RunInfo]:
        """Run directories of one entry, ordered by run index."""
        return sorted((r for r in self.runs if r.label == label), key=lambda r: r.run)

    def entries(self) -> dict[str, list[RunInfo]]:
        """Every entry (in order of first appearance) with its run directories (by run index)."""
        return {label: self.infos(label) for label in self.labels()}
