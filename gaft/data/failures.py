"""Frames left out, by reason, in words a user can act on: the count, the first frame's own message, the next
files, and what to check (:func:`prior_hints`).

``gaft data check``, ``gaft prior`` and a Stage 1 fit all count frames they could not use by a reason
key (``bad_depth_format``, ``too_small``, ``implausible_plane``); a bare ``bad_depth_format: 6`` does not
say which files or what is wrong with them. :class:`FailureTally` keeps, per reason, the message of the
first frame (which names its file and manifest line and says what was expected: "an 8-bit image …
expected 16-bit", "1x1 pixels") and where the next few are, and :meth:`FailureTally.text` writes them::

    bad_depth_format: 6 (first: depth file /set/depth/0.png is an 8-bit image: ... expected 16-bit
    (/set/manifest.csv, line 2); also /set/manifest.csv, line 3; line 4; and 3 more)
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

EXAMPLES = 3  # places named per reason after the first message
UNEXPECTED = "unexpected_error"  # reason of a frame that failed in a way no reader anticipated
RANSAC_FAILURES = ("degenerate_seed_points", "low_inlier_fraction", "implausible_plane")
READER_FAILURES = ("missing_file", "unreadable_file", "bad_depth_format", "size_mismatch", "bad_rgb_format",
                   "too_small", UNEXPECTED)
MILLIMETRE_DEPTH = 50.0  # metres: a median valid depth beyond this is almost surely millimetres read as metres


@dataclass
class FailureTally:
    """Counts by reason, with the first message and the next places of each."""

    counts: Counter = field(default_factory=Counter)
    first: dict[str, str] = field(default_factory=dict)  # reason → message of its first frame
    places: dict[str, list[str]] = field(default_factory=dict)  # reason → where its next frames are

    def add(self, reason: str, message: str = "", where: str = "") -> None:
        """Count one frame left out for ``reason``; ``message`` says why (its file and line), ``where`` is
        its place (file and line, or frame id) when ``message`` does not say it."""
        self.counts[reason] += 1
        if reason not in self.first:
            self.first[reason] = message or where
        elif where and len(self.places.setdefault(reason, [])) < EXAMPLES:
            self.places[reason].append(where)

    def __bool__(self) -> bool:
        return bool(self.counts)

    def as_dict(self) -> dict[str, int]:
        return dict(sorted(self.counts.items()))

    def describe(self, reason: str) -> str:
        """``reason: N (first: MESSAGE; also PLACE, PLACE and K more)``."""
        n, first, places = self.counts[reason], self.first.get(reason, ""), self.places.get(reason, [])
        if not first:
            return f"{reason}: {n}"
        more = n - 1 - len(places)
        also = "; also " + ", ".join(places) if places else ""
        tail = f" and {more} more" if more > 0 and places else (f"; and {more} more" if more > 0 else "")
        return f"{reason}: {n} (first: {first}{also}{tail})"

    def text(self, separator: str = "; ") -> str:
        """Every reason, most frequent first."""
        order = sorted(self.counts, key=lambda r: (-self.counts[r], r))
        return separator.join(self.describe(reason) for reason in order)


def prior_hints(failures: dict[str, int], frames: int, median_depth: float | None) -> list[str]:
    """What to check, from the failures by reason over ``frames`` frames and the median valid depth (metres)."""
    hints = []
    if median_depth is not None and median_depth > MILLIMETRE_DEPTH:
        hints.append(f"the median valid depth is {median_depth:.0f} m: depth values look like millimetres stored as "
                     "metres: check depth_scale in the camera file (0.001 for millimetres)")
    if not frames:
        return hints
    ransac = sum(failures.get(r, 0) for r in RANSAC_FAILURES)
    if ransac > frames / 2:
        hints.append(f"RANSAC found no ground plane on {ransac} of {frames} frames: check depth_scale (depth must be "
                     "in metres; the inlier threshold is 0.02 m) and the intrinsics; a camera that does not see the "
                     "ground in its lowest rows needs another prior (FixedPlane, DepthOnly)")
    if failures.get("too_few_seed_points", 0) > frames / 2:
        hints.append(f"the lowest image rows hold too little valid depth on {failures['too_few_seed_points']} of "
                     f"{frames} frames: check depth_max, that the images are upright and that the camera sees the "
                     "ground just ahead")
    if failures.get("no_valid_depth", 0) > frames / 2:
        hints.append(f"no valid depth on {failures['no_valid_depth']} of {frames} frames: check depth_scale and "
                     "depth_max (depth at or beyond depth_max is invalid) and that the depth files hold depth")
    unreadable = {r: failures[r] for r in READER_FAILURES if failures.get(r)}
    if sum(unreadable.values()) > frames / 2:
        counts = ", ".join(f"{r}: {n}" for r, n in unreadable.items())
        hints.append(f"{sum(unreadable.values())} of {frames} frames could not be read ({counts}): check the "
                     "manifest's paths and the camera file's width and height")
    return hints
