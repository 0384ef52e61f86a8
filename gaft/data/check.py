"""``gaft data check ROOT``: what a data set holds and what will go wrong with it, before any training.

A traversal set (``rgb,depth,...`` manifest, docs/method.md §2.1): frames and sequences, files the
manifest names that are missing, each camera file and what is suspicious in it (unknown keys, a
principal point outside the image), and on a sample of frames spread over the manifest the share of
valid depth, the depth range, the frames that cannot be read and the prior's failures by reason, with
the same hints as ``gaft prior`` (a median depth beyond 50 m: millimetres stored as metres). A hazard
set (``path,label,scenario,...`` manifest, §2.2) is validated as Stage 2 validates it (every image's
header and end, paths inside the root) and its counts and image sizes are listed.

Whatever makes the set unusable (an unreadable manifest or camera file, a sample with no readable
frame or no valid prior) is a problem: :attr:`DataCheck.ok` is False and the command exits non-zero.
"""

from __future__ import annotations

import csv
import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gaft.data.failures import READER_FAILURES, UNEXPECTED, FailureTally, prior_hints
from gaft.data.frame_prior import compute_prior
from gaft.data.rgbd import MANIFEST, FrameError, TraversalSet
from gaft.priors.variants import GeometricPrior

DEPTH_PERCENTILES = (1, 50, 99)
FUTURE_SLACK_S = 86_400.0  # a timestamp more than a day ahead of the checking machine's clock is in the future


@dataclass
class DataCheck:
    """Statistics of one data set: ``lines`` to print, ``warnings`` (suspicious), ``problems`` (unusable)."""

    root: Path
    kind: str  # "traversal" or "hazard"
    lines: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    stats: dict = field(default_factory=dict)  # the numbers behind the lines (for tests and scripts)

    @property
    def ok(self) -> bool:
        return not self.problems

    def text(self) -> str:
        out = [f"{self.kind} set {self.root}", *(f"  {line}" for line in self.lines)]
        out += [f"warning: {w}" for w in self.warnings] + [f"problem: {p}" for p in self.problems]
        return "\n".join(out)


def manifest_kind(root: str | os.PathLike, manifest: str = MANIFEST) -> str:
    """``"hazard"`` when ``ROOT/manifest`` has the hazard set's columns (path, label), else ``"traversal"``."""
    try:
        with open(Path(root) / manifest, newline="", encoding="utf-8-sig", errors="replace") as handle:
            header = [h.strip() for h in next(csv.reader(handle), [])]
    except OSError:
        return "traversal"  # the traversal reader says what is missing
    return "hazard" if {"path", "label"} <= set(header) else "traversal"


def check_dataset(root: str | os.PathLike, sample: int = 32, prior: GeometricPrior | None = None, size: int = 224,
                  crop: int = 448, allow_outside_root: bool = False) -> DataCheck:
    """Check the traversal or hazard set at ``root`` (the kind is told by the manifest's header).

    Args:
        sample: traversal frames read and given a prior, spread evenly over the manifest (0: none).
        prior: the prior variant tried on the sample (default: Proximity with the paper's parameters).
        size: side of the preprocessed frame the prior is computed at (docs/method.md §3).
        crop: largest side of the bottom-centre square crop (docs/method.md §3).
        allow_outside_root: accept manifest paths that leave ``root`` (absolute, ``..``, a symlink out).

    Raises:
        DatasetError or ManifestError: the manifest or a camera file cannot be used (naming the line or key).
    """
    if manifest_kind(root) == "hazard":
        return check_hazard(root, allow_outside_root=allow_outside_root)
    return check_traversal(root, sample, prior, size, crop, allow_outside_root)


def check_traversal(root: str | os.PathLike, sample: int = 32, prior: GeometricPrior | None = None, size: int = 224,
                    crop: int = 448, allow_outside_root: bool = False) -> DataCheck:
    from gaft.priors.variants import Proximity

    prior = prior if prior is not None else Proximity()
    dataset = TraversalSet(root, allow_outside_root=allow_outside_root)
    check = DataCheck(Path(root), "traversal")
    n = len(dataset)
    sequences = len({s for s in dataset.sequences if s})
    check.lines.append(f"{n} frames, {sequences} sequence(s)" if sequences else f"{n} frames, no sequence column")
    for name, file in dataset.camera_files.items():
        c, d = file.camera, file.depth
        check.lines.append(f"camera {name}: {c.width}x{c.height}, fx {c.fx:g}, fy {c.fy:g}, cx {c.cx:g}, cy {c.cy:g}, "
                           f"depth_scale {d.scale:g} m per unit, depth_max {d.max if d.max is not None else 'none'}")
    check.warnings += dataset.warnings + timestamp_warnings(dataset)

    missing: dict[str, list[str]] = {"rgb": [], "depth": []}
    for i in range(n):
        for column, relative in dataset.files(i).items():
            if column in missing and not (dataset.root / relative).is_file():
                missing[column].append(f"{dataset.location(i)}: {relative}")
    for column, where in missing.items():
        if where:
            check.warnings.append(f"{len(where)} {column} file(s) missing, e.g. {where[0]}")
    check.stats["missing"] = {k: len(v) for k, v in missing.items()}

    picks = sorted({int(round(x)) for x in np.linspace(0, n - 1, min(sample, n))}) if sample > 0 else []
    shares, medians, depths = [], [], []
    tally = FailureTally()  # by reason, with the first frame's message and the next places
    valid_priors = 0
    for i in picks:
        try:
            frame = dataset.frame(i)
        except FrameError as exc:
            tally.add(exc.reason, str(exc), _line(dataset, i))
            continue
        except Exception as exc:  # counted like gaft prior counts it
            tally.add(UNEXPECTED, f"{dataset.location(i)}: {type(exc).__name__}: {exc}", _line(dataset, i))
            continue
        valid = frame.depth > 0  # [H, W]
        shares.append(float(valid.mean()))
        if valid.any():
            values = frame.depth[valid]
            medians.append(float(np.median(values)))
            depths.append(values[:: max(1, values.size // 4096)])  # a few thousand per frame for the range
        _, result = compute_prior(prior, frame.rgb, frame.depth, frame.camera, dataset.frame_ids[i], size=size,
                                  crop=crop)
        if result.failure:
            where = f"{dataset.location(i)} (frame {dataset.frame_ids[i]})"
            tally.add(result.failure, f"{where}: {result.detail}" if result.detail else where, _line(dataset, i))
        else:
            valid_priors += 1
    failures = tally.as_dict()
    read = len(picks) - sum(failures.get(r, 0) for r in READER_FAILURES)
    median_depth = float(np.median(medians)) if medians else None
    check.stats.update(sampled=len(picks), readable=read, valid_priors=valid_priors, failures=dict(failures),
                       valid_depth_share=float(np.mean(shares)) if shares else None, median_depth_m=median_depth)
    if picks:
        check.lines.append(f"sample of {len(picks)} frames: {read} readable, {valid_priors} with a valid prior "
                           f"({prior.name})")
    if shares:
        check.lines.append(f"valid depth: {100 * np.mean(shares):.1f} % of pixels on average (least "
                           f"{100 * min(shares):.1f} %, most {100 * max(shares):.1f} %)")
    if depths:
        low, mid, high = np.percentile(np.concatenate(depths), DEPTH_PERCENTILES)
        check.stats["depth_percentiles_m"] = [float(low), float(mid), float(high)]
        check.lines.append(f"valid depth range: {low:.3g} m (1st percentile), {mid:.3g} m (median), {high:.3g} m "
                           "(99th percentile)")
    if tally:
        check.lines.append("failures by reason: " + tally.text())
    check.warnings += prior_hints(failures, len(picks), median_depth)
    if picks and not read:
        check.problems.append(f"none of the {len(picks)} sampled frames could be read")
    elif picks and not valid_priors:
        check.problems.append(f"no sampled frame has a valid prior ({prior.name}): 'gaft prior' would produce nothing")
    return check


def timestamp_warnings(dataset: TraversalSet, now: float | None = None) -> list[str]:
    """What is suspicious in a manifest's ``timestamp`` column (docs/method.md §14 D2.3): times in the future
    (beyond a day of clock slack: the recorder's clock, or milliseconds read as seconds) and times that go
    backwards within a sequence (frames listed out of order). A value that is not a number is refused by the
    reader itself, naming its line."""
    import time

    stamps = dataset.timestamps
    if all(t is None for t in stamps):
        return []
    now = time.time() if now is None else now
    warnings = []
    future = [i for i, t in enumerate(stamps) if t is not None and t > now + FUTURE_SLACK_S]
    if future:
        warnings.append(f"{len(future)} timestamp(s) lie in the future, e.g. {dataset.location(future[0])}: "
                        f"{stamps[future[0]]:.3f} s (now {now:.0f} s since the epoch): the recorder's clock, or "
                        "milliseconds stored as seconds?")
    last: dict[str, int] = {}  # sequence → index of its previous frame with a timestamp
    backwards = []
    for i, (sequence, t) in enumerate(zip(dataset.sequences, stamps, strict=True)):
        if t is None:
            continue
        previous = last.get(sequence)
        if previous is not None and t < stamps[previous]:
            backwards.append((i, previous))
        last[sequence] = i
    if backwards:
        i, previous = backwards[0]
        warnings.append(f"timestamps go backwards {len(backwards)} time(s) within a sequence, first at "
                        f"{dataset.location(i)}: {stamps[i]:.3f} s after {stamps[previous]:.3f} s "
                        f"({_line(dataset, previous)}): frames out of order, or sequences mixed without a "
                        "'sequence' column")
    return warnings


def check_hazard(root: str | os.PathLike, allow_outside_root: bool = False) -> DataCheck:
    from gaft.data.hazard import HazardManifest
    from gaft.data.image_header import image_header

    manifest = HazardManifest.load(root, allow_outside_root=allow_outside_root)  # header and end of every image
    check = DataCheck(Path(root), "hazard")
    labels = manifest.labels
    per_scenario = Counter(r.scenario for r in manifest.rows if r.label == 1)
    check.lines.append(f"{len(manifest)} frames: {int((labels == 1).sum())} positives ("
                       + ", ".join(f"{s}: {k}" for s, k in sorted(per_scenario.items())) + f"), "
                       f"{int((labels == 0).sum())} normals")
    sequences = {r.sequence for r in manifest.rows if r.sequence}
    if sequences:
        check.lines.append(f"{len(sequences)} sequence(s)")
    shapes = Counter()
    for row in manifest.rows:
        header = image_header(manifest.root / row.path)
        shapes[(header.width, header.height, header.channels)] += 1
    check.lines.append("image sizes: " + ", ".join(f"{w}x{h}x{c}: {k}" for (w, h, c), k in shapes.most_common(5))
                       + (f", and {len(shapes) - 5} more sizes" if len(shapes) > 5 else ""))
    check.stats.update(frames=len(manifest), scenarios=dict(per_scenario), normals=int((labels == 0).sum()),
                       sizes={f"{w}x{h}x{c}": k for (w, h, c), k in shapes.items()})
    return check


def _line(dataset: TraversalSet, i: int) -> str:
    """``line N`` of frame ``i`` (its manifest is named by the first message of the same reason)."""
    return dataset.location(i).removeprefix(f"{dataset.manifest_path}, ")
