"""The reproducibility contract, in numbers, and the comparison that checks it.

What gaft promises (README "Reproducibility", docs/method.md §15):

- **Bit for bit** on the same machine, with the same thread count and the same settings: a rerun, a run
  resumed after a kill, cached against recomputed features.
- **Within a tolerance** everywhere else: another CPU (MKL and oneDNN pick other kernels per vendor and
  instruction set), another thread count (float reductions are summed in another order), ``--parallel N``
  (each step gets ``cpus // N`` threads), submitit against the sequential launcher.

The tolerances below were set from measured variation (docs/method.md §15 gives the figures); each sits about
ten times above the largest difference seen. Integers and text (counts, labels, scenario names, split ids)
are compared exactly: they are decided away from ties. A threshold lies between two scores, so a change of
the scores by about their tolerance can move a frame that lies within that distance of the threshold to the
other side: one count moves by one, and the metrics of that row with it. :func:`compare_trees` reports such
a row as a difference; a test that runs where near-ties are possible says so.

The comparison is here, in the package, and not in the tests, because ``bench/study.py`` (which must not
import the tests) and users comparing two runs of their own need it as well.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

# Relative tolerances, as a fraction of the value's scale (max(1, |value|) for a scalar, the largest |value|
# of a tensor for a tensor). Measured on the golden study (docs/method.md §15): a trained run's thresholds move
# by up to 2.1e-4 between an Intel Xeon and an AMD EPYC or with PyTorch's non-vectorised kernels, by 6e-7
# between 1 and 2 threads on one CPU; frozen and supervised thresholds by 1e-6.
RESULTS_RTOL = 2e-3
"""Float cells of ``results.csv`` and report tables (thresholds, F2 means, interval ends)."""
TENSOR_RTOL = 1e-4
"""Tensors of one training run with another thread count on the same CPU (measured: 6.9e-6 of the scale).

Not a promise across CPUs or kernel sets: Adam's first steps move an entry by about the learning rate whatever
the size of its gradient, so an entry whose gradient is near zero (a LoRA ``B`` after three steps) can take
the other sign on another CPU (measured: 1.4 of the scale). What such a run promises across CPUs is its
results (thresholds within ``RESULTS_RTOL``), not its adapter's bits."""


@dataclass
class Comparison:
    """What :func:`compare_trees` found: identical files, files equal within tolerance, and differences."""

    identical: list[str] = field(default_factory=list)
    within: list[str] = field(default_factory=list)
    differences: list[str] = field(default_factory=list)
    largest: float = 0.0  # the largest relative difference seen in a float or tensor
    largest_at: str = ""

    @property
    def ok(self) -> bool:
        return not self.differences

    def summary(self) -> str:
        n = len(self.identical) + len(self.within) + len(self.differences)
        text = (f"{len(self.identical)} of {n} files identical, {len(self.within)} equal within tolerance, "
                f"{len(self.differences)} different; largest relative difference {self.largest:.3g}")
        return text + (f" ({self.largest_at})" if self.largest_at else "")

    def _seen(self, difference: float, where: str) -> None:
        if difference > self.largest:
            self.largest, self.largest_at = difference, where


def relative_difference(a: float, b: float) -> float:
    """|a - b| on the scale max(1, |b|); 0 for two NaNs of the same cell (an undefined lead stays undefined)."""
    if math.isnan(a) or math.isnan(b):
        return 0.0 if math.isnan(a) and math.isnan(b) else math.inf
    if math.isinf(a) or math.isinf(b):
        return 0.0 if a == b else math.inf
    return abs(a - b) / max(1.0, abs(b))


def _number(text: str) -> float | None:
    try:
        return float(text)
    except ValueError:
        return None


def compare_cells(got: str, want: str, where: str, found: Comparison, rtol: float = RESULTS_RTOL) -> str | None:
    """``None`` when two CSV cells agree under the contract, else the difference in words.

    Integers and text must be equal; a cell that reads as a float with a decimal point or exponent is
    compared within ``rtol``."""
    if got == want:
        return None
    g, w = _number(got), _number(want)
    is_float = g is not None and w is not None and any(c in want + got for c in ".eEn")
    if not is_float:
        return f"{where}: {got!r} != {want!r}"
    difference = relative_difference(g, w)
    found._seen(difference, where)
    return None if difference <= rtol else f"{where}: {got!r} != {want!r} (relative difference {difference:.3g})"


def compare_csv(got: Path, want: Path, found: Comparison, columns: Iterable[str] | None = None,
                rtol: float = RESULTS_RTOL) -> list[str]:
    """Cell-by-cell differences between two CSV files with a header (``columns``: only these, default all
    of ``want``'s); columns that ``got`` has after ``want``'s are allowed (newer outputs)."""
    with got.open(newline="") as handle:
        rows_got = list(csv.DictReader(handle))
    with want.open(newline="") as handle:
        reader = csv.DictReader(handle)
        rows_want, header = list(reader), list(reader.fieldnames or [])
    if len(rows_got) != len(rows_want):
        return [f"{got}: {len(rows_got)} rows, expected {len(rows_want)}"]
    keys = list(columns) if columns is not None else header
    problems = []
    for i, (g, w) in enumerate(zip(rows_got, rows_want)):
        if list(g)[: len(header)] != header:
            return [f"{got}: columns {list(g)} do not begin with {header}"]
        for key in keys:
            problem = compare_cells(g[key], w[key], f"{got}, row {i + 1}, {key}", found, rtol)
            if problem:
                problems.append(problem)
    return problems


def compare_tensors(got: Path, want: Path, found: Comparison, rtol: float = TENSOR_RTOL) -> list[str]:
    """Differences between two safetensors files: the same names, shapes and dtypes, values within ``rtol``
    of each tensor's scale; the metadata headers must be equal."""
    from safetensors import safe_open

    with safe_open(str(got), "pt") as g, safe_open(str(want), "pt") as w:
        problems = _compare_metadata(g.metadata() or {}, w.metadata() or {}, f"{got} (header)", found, rtol)
        if set(g.keys()) != set(w.keys()):
            return [*problems, f"{got}: tensors {sorted(g.keys())} != {sorted(w.keys())}"]
        for key in sorted(w.keys()):
            a, b = g.get_tensor(key), w.get_tensor(key)
            if a.shape != b.shape or a.dtype != b.dtype:
                problems.append(f"{got}: {key} is {a.dtype}{list(a.shape)}, expected {b.dtype}{list(b.shape)}")
                continue
            if not a.is_floating_point():
                if not bool((a == b).all()):
                    problems.append(f"{got}: {key} differs")
                continue
            scale = float(b.abs().max()) if b.numel() else 0.0
            difference = float((a.double() - b.double()).abs().max()) / max(scale, 1e-12) if b.numel() else 0.0
            found._seen(difference, f"{got.name}:{key}")
            if difference > rtol:
                problems.append(f"{got}: {key} differs by {difference:.3g} of its scale (tolerance {rtol:g})")
        return problems


def _compare_metadata(got: dict[str, str], want: dict[str, str], where: str, found: Comparison,
                      rtol: float) -> list[str]:
    """A safetensors header's values are strings; those holding JSON (gaft's records, with the training's final
    losses) are compared as JSON, the others exactly."""
    if set(got) != set(want):
        return [f"{where}: keys {sorted(got)} != {sorted(want)}"]
    problems = []
    for key in want:
        try:
            a, b = json.loads(got[key]), json.loads(want[key])
        except ValueError:
            a, b = got[key], want[key]
        problems += compare_json(a, b, f"{where}.{key}", found, rtol)
    return problems


def compare_json(got: object, want: object, where: str, found: Comparison, rtol: float = RESULTS_RTOL) -> list[str]:
    """Differences between two decoded JSON values: structure, text and integers exactly, floats within ``rtol``."""
    if isinstance(want, dict) and isinstance(got, dict):
        if set(got) != set(want):
            return [f"{where}: keys {sorted(got)} != {sorted(want)}"]
        return [p for k in want for p in compare_json(got[k], want[k], f"{where}.{k}", found, rtol)]
    if isinstance(want, list) and isinstance(got, list):
        if len(got) != len(want):
            return [f"{where}: {len(got)} items, expected {len(want)}"]
        return [p for i, (g, w) in enumerate(zip(got, want)) for p in compare_json(g, w, f"{where}[{i}]", found, rtol)]
    if isinstance(want, float) and isinstance(got, int | float) and not isinstance(got, bool):
        difference = relative_difference(float(got), want)
        found._seen(difference, where)
        return [] if difference <= rtol else [f"{where}: {got!r} != {want!r}"]
    return [] if got == want else [f"{where}: {got!r} != {want!r}"]


def compare_files(got: Path, want: Path, found: Comparison) -> list[str]:
    """Differences between two files under the contract, by kind: CSV, safetensors, JSON, or bytes."""
    if got.read_bytes() == want.read_bytes():
        found.identical.append(str(want))
        return []
    if want.suffix == ".csv":
        problems = compare_csv(got, want, found)
    elif want.suffix == ".safetensors":
        problems = compare_tensors(got, want, found)
    elif want.suffix == ".json":
        problems = compare_json(json.loads(got.read_text()), json.loads(want.read_text()), str(got), found,
                                 RESULTS_RTOL)
    else:
        problems = [f"{got}: bytes differ from {want}"]
    (found.differences if problems else found.within).extend(problems or [str(want)])
    return problems


def compare_trees(got: Path, want: Path, files: Iterable[str]) -> Comparison:
    """The files ``files`` (relative paths) of two output folders compared under the contract."""
    found = Comparison()
    for rel in files:
        a, b = Path(got) / rel, Path(want) / rel
        if not a.is_file() or not b.is_file():
            found.differences.append(f"{rel}: missing in {got if not a.is_file() else want}")
            continue
        compare_files(a, b, found)
    return found
