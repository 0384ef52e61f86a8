"""Frames left out, by reason, in words a user can act on: the count, the first frame's own message, the next files.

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
