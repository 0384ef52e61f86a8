"""Timestamps of recorded streams: exact text form, nearest-timestamp pairing and subsampling.

Times are integer nanoseconds (ROS ``stamp.sec * 10**9 + stamp.nanosec``) everywhere, so that a frame's
time survives the round trip through a CSV file exactly. Every function here is pure (arrays in, index
arrays out).
"""

from __future__ import annotations

from decimal import Decimal, InvalidOperation

import numpy as np

NS = 1_000_000_000


def stamp_text(ns: int) -> str:
    """Seconds with nine decimals, exact: ``1700000000123456789`` → ``"1700000000.123456789"``."""
    ns = int(ns)
    sign = "-" if ns < 0 else ""
    ns = abs(ns)
    return f"{sign}{ns // NS}.{ns % NS:09d}"


def parse_seconds(text: str) -> int:
    """Nanoseconds of a decimal number of seconds (``"12.5"``, ``"1700000000.123456789"``), exactly.

    Raises ValueError for anything else (``nan``, ``inf``, empty, more than nine decimals of precision are
    rounded to the nearest nanosecond).
    """
    try:
        value = Decimal(text.strip())
    except InvalidOperation:
        raise ValueError(f"{text!r} is not a number of seconds") from None
    if not value.is_finite():
        raise ValueError(f"{text!r} is not a finite number of seconds")
    return int((value * NS).to_integral_value())


def first_of_each_stamp(stamps: np.ndarray) -> np.ndarray:
    """Indices that sort ``stamps`` [N] ascending, keeping only the first message of each repeated stamp.

    A repeated stamp is a driver resending a frame; pairing needs one message per instant.
    """
    stamps = np.asarray(stamps, dtype=np.int64)
    order = np.argsort(stamps, kind="stable")
    if order.size == 0:
        return order
    ordered = stamps[order]
    keep = np.ones(order.size, dtype=bool)
    keep[1:] = ordered[1:] != ordered[:-1]
    return order[keep]


def _nearest(sorted_from: np.ndarray, sorted_to: np.ndarray) -> np.ndarray:
    """For each value of ``sorted_from``, the index of the nearest value of ``sorted_to`` (earlier on a tie)."""
    right = np.searchsorted(sorted_to, sorted_from, side="left")  # first to >= from
    right = np.clip(right, 0, sorted_to.size - 1)
    left = np.clip(right - 1, 0, sorted_to.size - 1)
    pick_left = np.abs(sorted_from - sorted_to[left]) <= np.abs(sorted_to[right] - sorted_from)
    return np.where(pick_left, left, right)


def pair_nearest(a: np.ndarray, b: np.ndarray, tolerance_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """Pair two streams by nearest timestamp: ``(ia, ib)``, indices into ``a`` [N] and ``b`` [M].

    Message i of ``a`` and j of ``b`` are paired when each is the other's nearest message and
    ``|a[i] - b[j]| <= tolerance_ns``; so a message is used at most once, streams at different rates pair
    each slow message with its nearest fast one, and a missing message leaves its partner unpaired instead
    of shifting the pairing. Stamps should be unique within a stream (:func:`first_of_each_stamp`); pairs
    come in ascending time of ``a``.
    """
    a = np.asarray(a, dtype=np.int64)
    b = np.asarray(b, dtype=np.int64)
    if a.size == 0 or b.size == 0:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty
    oa, ob = np.argsort(a, kind="stable"), np.argsort(b, kind="stable")
    sa, sb = a[oa], b[ob]
    a_to_b = _nearest(sa, sb)  # [N] positions in sb
    b_to_a = _nearest(sb, sa)  # [M] positions in sa
    i = np.arange(sa.size)
    mutual = (b_to_a[a_to_b] == i) & (np.abs(sa - sb[a_to_b]) <= tolerance_ns)
    return oa[i[mutual]], ob[a_to_b[mutual]]


def subsample(stamps: np.ndarray, every: int = 1, max_hz: float | None = None) -> np.ndarray:
    """Indices of the messages kept from ``stamps`` [N] (ascending): every ``every``-th, then at most ``max_hz``.

    ``every = 3`` keeps messages 0, 3, 6, ... of the stream. ``max_hz`` then keeps a message when at least
    one period (``1 / max_hz``) has passed since the last kept one, less half the stream's median interval,
    so that timestamp jitter does not make a 30 Hz stream thinned to 10 Hz skip a frame now and then.
    """
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    if max_hz is not None and not max_hz > 0:
        raise ValueError(f"max_hz must be > 0, got {max_hz}")
    stamps = np.asarray(stamps, dtype=np.int64)
    if stamps.size and np.any(np.diff(stamps) < 0):
        raise ValueError("subsample needs ascending stamps")
    kept = np.arange(0, stamps.size, every)
    if max_hz is None or kept.size < 2:
        return kept
    period = NS / max_hz
    median = float(np.median(np.diff(stamps[kept])))
    threshold = period - median / 2
    chosen = [kept[0]]
    last = stamps[kept[0]]
    for index in kept[1:]:  # greedy thinning: one pass over the kept messages, not over pixels
        if stamps[index] - last >= threshold:
            chosen.append(index)
            last = stamps[index]
    return np.asarray(chosen, dtype=np.int64)
