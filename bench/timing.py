"""Shared by the bench scripts (not a benchmark itself): median timing of cases that alternate.

    from timing import median_times   # the scripts run as ``python bench/NAME.py``, so bench/ is on the path
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence


def median_times(steps: Sequence[Callable[[], object]], iters: int, warmup: int,
                 sync: Callable[[], object] = lambda: None) -> list[float]:
    """Median seconds per call of each step; the steps alternate so that load drift on shared cores hits
    them alike. ``sync`` (e.g. ``torch.cuda.synchronize``) runs around every timed call."""
    for _ in range(warmup):
        for step in steps:
            step()
    sync()
    records: list[list[float]] = [[] for _ in steps]
    for _ in range(iters):
        for step, record in zip(steps, records):
            sync()
            start = time.perf_counter()
            step()
            sync()
            record.append(time.perf_counter() - start)
    return [sorted(r)[len(r) // 2] for r in records]
