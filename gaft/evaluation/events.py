"""Event-level evaluation: does the alarm fire before the intervention, how early, how often falsely.

A frame-level F2 says how many frames are classified right; a robot operator asks about events. The
definitions, used alike by ``gaft detect --evaluate`` and inside the LOSO protocol (docs/method.md §9):

- **Time order.** Frames are grouped by their ``sequence`` (an approach run or a traversal) and ordered by
  ``timestamp`` when every frame has one (ties keep the input order), else by their order in the input. A frame with
  an empty sequence is a sequence of its own.
- **Frame flag.** ``above[t]``: the frame's score reaches the threshold (probability ≥ threshold for a
  detector, logit ≥ threshold for the protocol's probe: the same rule as the confusion counts).
- **Temporal alarm k/n.** ``alarm[t]`` holds when at least ``k`` of the frames ``t-n+1 .. t`` of the same
  sequence are above (at the start of a sequence, of those seen so far). ``1/1`` is the frame flag itself.
- **Failure sequence.** A sequence with at least one positive (label 1) frame. Its *last pre-intervention
  frame* L is its last positive frame in time order; the intervention follows it, and frames after L are
  not evaluated. The alarm *fired before the intervention* when ``alarm[t]`` holds for some ``t ≤ L``; the
  first such frame is F. *Lead* = L − F frames (0: it fired on the last pre-intervention frame only) and
  ``timestamp[L] − timestamp[F]`` seconds where timestamps exist. Earlier normal-labelled frames of a
  failure sequence belong to its approach: an alarm there counts as early, not as false.
- **Event recall** = detected failure sequences / failure sequences (NaN without failure sequences).
- **False alarm** (normal sequences: those without a positive frame) = an alarm *onset*, a frame in alarm
  whose predecessor in the same sequence is not (the first frame of a sequence has an "off" predecessor).
  An alarm that stays on for fifty frames is one false alarm: one stop of the robot, which is what an
  operator experiences. The share of normal frames in alarm is reported beside it
  (``alarm_frame_rate``).
- **False alarms per 1,000 frames** = 1000 · onsets / normal frames. **Per minute** (timestamps only) =
  60 · onsets / normal seconds, where a normal sequence of n frames lasts ``t_last − t_first + Δ`` with Δ
  its median frame interval (the median over all normal sequences for a one-frame sequence), i.e. n · Δ
  at a steady rate.

Everything is vectorised over the frames and sequences of a set; nothing loops over frames in Python.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from gaft.errors import UserError

_ALARM_RULE = re.compile(r"^\s*(\d+)\s*/\s*(\d+)\s*$")


class AlarmRuleError(UserError, ValueError):
    """A temporal alarm rule that is not ``k/n`` with 1 ≤ k ≤ n."""


def parse_alarm(text: str | Sequence[int]) -> tuple[int, int]:
    """``"k/n"`` (or a pair) → ``(k, n)``: alarm when k of the last n frames reach the threshold."""
    if isinstance(text, str):
        match = _ALARM_RULE.match(text)
        if match is None:
            raise AlarmRuleError(f"alarm rule must be 'k/n' (alarm when k of the last n frames reach the "
                                 f"threshold, e.g. '1/1' or '3/5'), got {text!r}")
        k, n = int(match.group(1)), int(match.group(2))
    else:
        k, n = (int(v) for v in text)
    if not 1 <= k <= n:
        raise AlarmRuleError(f"alarm rule k/n needs 1 <= k <= n, got {k}/{n}")
    return k, n


# frame-level building blocks --------------------------------------------------------------------


def _run_starts(n: int, group: np.ndarray | None) -> np.ndarray:
    """[n] bool: frame t starts a run of equal ``group`` values (a new sequence)."""
    new = np.zeros(n, dtype=bool)
    if n:
        new[0] = True
    if group is not None and n > 1:
        group = np.asarray(group)
        new[1:] = group[1:] != group[:-1]
    return new


def temporal_alarm(above: np.ndarray, k: int = 1, n: int = 1, group: np.ndarray | None = None) -> np.ndarray:
    """k-of-n alarm of frames in time order → [T] bool.

    Args:
        above: [T] bool, the frame reaches the threshold.
        k, n: alarm when at least ``k`` of the last ``n`` frames are above.
        group: optional [T] sequence of each frame; a window never reaches back past a change of value
            (frames of one sequence must be contiguous).
    """
    parse_alarm((k, n))
    above = np.asarray(above, dtype=bool)
    t = np.arange(above.shape[0])
    counts = np.concatenate([[0], np.cumsum(above, dtype=np.int64)])  # [T + 1]
    start = np.maximum.accumulate(np.where(_run_starts(len(t), group), t, 0)) if len(t) else t
    low = np.maximum(t - n + 1, start)
    return (counts[t + 1] - counts[low]) >= k


def alarm_onsets(alarm: np.ndarray, group: np.ndarray | None = None) -> np.ndarray:
    """[T] bool: the alarm switches on at frame t (off before it, or t starts a sequence)."""
    alarm = np.asarray(alarm, dtype=bool)
    before = np.concatenate([[False], alarm[:-1]]) if len(alarm) else alarm
    before = before & ~_run_starts(len(alarm), group)
    return alarm & ~before


class StreamingAlarm:
    """The k-of-n alarm over frames that arrive in batches: equal to :func:`temporal_alarm` on the whole stream.

    ``alarm(above, group)`` takes the next frames; ``group`` (optional) names each frame's sequence, and a
    change of value restarts the window, also across batches.
    """

    def __init__(self, k: int = 1, n: int = 1) -> None:
        self.k, self.n = parse_alarm((k, n))
        self._above = np.zeros(0, dtype=bool)  # the last n - 1 frames
        self._run = np.zeros(0, dtype=np.int64)  # their run (sequence) numbers
        self._last: Any = None  # group of the last frame seen
        self._count = 0  # runs so far

    def __call__(self, above: np.ndarray, group: np.ndarray | None = None) -> np.ndarray:
        above = np.asarray(above, dtype=bool)
        m = len(above)
        if not m:
            return above.copy()
        change = np.zeros(m, dtype=bool)
        if group is not None:
            group = np.asarray(group)
            change[1:] = group[1:] != group[:-1]
            change[0] = self._last is None or bool(group[0] != self._last)
            self._last = group[-1]
        elif self._count == 0:
            change[0] = True
        runs = self._count + np.cumsum(change)  # [m] run number of each new frame
        self._count = int(runs[-1])
        stream = np.concatenate([self._above, above])
        groups = np.concatenate([self._run, runs])
        alarm = temporal_alarm(stream, self.k, self.n, groups)[len(self._above):]
        keep = self.n - 1
        self._above, self._run = (stream[len(stream) - keep:], groups[len(groups) - keep:]) if keep else (
            stream[:0], groups[:0])
        return alarm


def sequence_codes(sequence: np.ndarray) -> np.ndarray:
    """[N] int code per frame: equal names share a code; every empty name gets a code of its own."""
    names = np.asarray(sequence).astype(str)
    _, codes = np.unique(names, return_inverse=True)
    codes = codes.astype(np.int64).reshape(-1)
    empty = names == ""
    codes[empty] = codes.max(initial=-1) + 1 + np.arange(int(empty.sum()))
    return codes


def time_order(sequence: np.ndarray, timestamp: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Frames grouped by sequence, each sequence in time order → (order [N] row indices, code [N] of ordered rows).

    Sequences follow the order of their codes (:func:`sequence_codes`); inside one, frames go by
    ``timestamp`` (NaN last), ties and missing timestamps by input order.
    """
    codes = sequence_codes(sequence)
    n = len(codes)
    keys = [np.arange(n)]
    if timestamp is not None:
        ts = np.asarray(timestamp, dtype=np.float64)
        keys += [np.where(np.isnan(ts), np.inf, ts)]
    keys.append(codes)
    order = np.lexsort(keys)  # last key is the primary one
    return order, codes[order]


# per-sequence outcomes --------------------------------------------------------------------------


@dataclass(frozen=True)
class EventOutcome:
    """One failure sequence: did the alarm fire up to its last pre-intervention frame, and how early."""

    sequence: str
    frames: int  # frames up to and including the last pre-intervention frame
    positives: int  # positive frames among them
    detected: bool
    first_alarm: int | None  # position (0-based, time order) of the first frame in alarm, None when missed
    last_pre_intervention: int  # position of the last positive frame
    lead_frames: int | None  # last_pre_intervention - first_alarm
    lead_seconds: float | None  # timestamp difference, None when missed or without timestamps


@dataclass
class EventReport:
    """Event-level results of one set of frames (see the module docstring for every definition)."""

    k: int
    n: int
    events: int  # failure sequences
    detected: int
    event_recall: float  # NaN without failure sequences
    mean_lead_frames: float  # over detected events; NaN when none
    mean_lead_seconds: float  # NaN when none detected or no timestamps
    normal_sequences: int
    normal_frames: int
    false_alarms: int  # alarm onsets on normal sequences
    false_alarms_per_1k: float  # NaN without normal frames
    normal_seconds: float  # NaN without timestamps
    false_alarms_per_minute: float  # NaN without timestamps
    alarm_frame_rate: float  # share of normal frames in alarm
    outcomes: list[EventOutcome] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (NaN → None)."""

        def clean(value: Any) -> Any:
            if isinstance(value, float) and not math.isfinite(value):
                return None
            if isinstance(value, dict):
                return {k: clean(v) for k, v in value.items()}
            if isinstance(value, list):
                return [clean(v) for v in value]
            return value

        return clean(asdict(self))


def _median_interval(ts: np.ndarray, code: np.ndarray) -> tuple[np.ndarray, float]:
    """Median frame interval of each sequence (NaN for one frame) and the median over all intervals."""
    same = code[1:] == code[:-1]
    gaps = np.diff(ts)[same]
    owner = code[1:][same]
    n_codes = int(code.max()) + 1 if len(code) else 0
    per = np.full(n_codes, np.nan)
    if len(gaps):
        order = np.lexsort((gaps, owner))
        g, o = gaps[order], owner[order]
        bounds = np.flatnonzero(np.r_[True, o[1:] != o[:-1], True])
        lo, hi = bounds[:-1], bounds[1:]
        # median of each sorted run: mean of its two middle entries (equal for odd lengths)
        per[o[lo]] = 0.5 * (g[lo + (hi - lo - 1) // 2] + g[lo + (hi - lo) // 2])
    pooled = float(np.median(gaps)) if len(gaps) else math.nan
    return per, pooled


def _finite_mean(values: np.ndarray) -> float:
    values = values[np.isfinite(values)]
    return float(np.mean(values)) if values.size else math.nan


def evaluate_events(
    above: np.ndarray,
    label: np.ndarray,
    sequence: np.ndarray,
    timestamp: np.ndarray | None = None,
    k: int = 1,
    n: int = 1,
    names: bool = True,
) -> EventReport:
    """Event recall, lead and false alarms of one set of frames (any order; see the module docstring).

    Args:
        above: [N] bool, the frame reaches the threshold.
        label: [N] 0/1, 1 = a frame of a pre-intervention window.
        sequence: [N] sequence of each frame (names or codes); an empty name is a sequence of its own.
        timestamp: optional [N] seconds; orders frames inside a sequence and gives leads in seconds (ignored
            unless every frame has a finite one).
        k, n: the temporal alarm rule.
        names: fill :attr:`EventReport.outcomes` (one record per failure sequence); the protocol, which
            needs only the counts, leaves it empty.
    """
    k, n = parse_alarm((k, n))
    above, label, sequence, timestamp = _frames(above, label, sequence, timestamp)
    order, code = time_order(sequence, timestamp)
    on, pos = above[order], label[order]
    alarm = temporal_alarm(on, k, n, code)
    total = len(code)
    idx = np.arange(total)
    starts = np.flatnonzero(_run_starts(total, code))  # [S] first ordered row of each sequence
    seq_of = np.cumsum(_run_starts(total, code)) - 1  # [N] sequence index 0..S-1 of each ordered row
    n_seq = len(starts)
    position = idx - starts[seq_of] if total else idx  # [N] position inside its sequence

    last_pos = np.full(n_seq, -1, dtype=np.int64)  # last positive position of each sequence
    np.maximum.at(last_pos, seq_of[pos], position[pos])
    failure = last_pos >= 0  # [S]
    in_window = failure[seq_of] & (position <= last_pos[seq_of])  # frames up to L of failure sequences
    first = np.full(n_seq, np.iinfo(np.int64).max, dtype=np.int64)
    hit = alarm & in_window
    np.minimum.at(first, seq_of[hit], position[hit])
    detected = failure & (first <= last_pos)
    lead = np.where(detected, last_pos - first, -1)
    ts = timestamp[order] if timestamp is not None else None
    lead_s = np.full(n_seq, np.nan)
    if ts is not None and detected.any():
        rows = np.flatnonzero(detected)
        lead_s[rows] = ts[starts[rows] + last_pos[rows]] - ts[starts[rows] + first[rows]]

    normal = ~failure[seq_of]  # [N] frames of normal sequences
    onsets = alarm_onsets(alarm, code) & normal
    normal_frames = int(normal.sum())
    false_alarms = int(onsets.sum())
    normal_seconds = _normal_seconds(ts, normal, seq_of, n_seq) if ts is not None and normal_frames else math.nan
    events, hits = int(failure.sum()), int(detected.sum())
    outcomes: list[EventOutcome] = []
    if names:
        seq_names = np.asarray(sequence)[order][starts].astype(str)
        positives = np.bincount(seq_of[pos & in_window], minlength=n_seq)
        outcomes = _outcomes(seq_names, failure, detected, last_pos, positives, first, lead, lead_s)
    return EventReport(
        k=k,
        n=n,
        events=events,
        detected=hits,
        event_recall=hits / events if events else math.nan,
        mean_lead_frames=float(np.mean(lead[detected])) if hits else math.nan,
        mean_lead_seconds=_finite_mean(lead_s[detected]),
        normal_sequences=int((~failure).sum()),
        normal_frames=normal_frames,
        false_alarms=false_alarms,
        false_alarms_per_1k=1000.0 * false_alarms / normal_frames if normal_frames else math.nan,
        normal_seconds=normal_seconds,
        false_alarms_per_minute=60.0 * false_alarms / normal_seconds if normal_seconds > 0 else math.nan,
        alarm_frame_rate=float(np.mean(alarm[normal])) if normal_frames else math.nan,
        outcomes=outcomes,
    )


def _frames(above, label, sequence, timestamp) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """The inputs of :func:`evaluate_events` as checked [N] arrays; a clock with a gap counts as none."""
    above = np.asarray(above, dtype=bool)
    label = np.asarray(label).astype(bool)
    sequence = np.asarray(sequence)
    if not (above.shape == label.shape == sequence.shape) or above.ndim != 1:
        raise ValueError(f"above, label and sequence must be [N] arrays of one length, got {above.shape}, "
                         f"{label.shape}, {sequence.shape}")
    if timestamp is not None:
        timestamp = np.asarray(timestamp, dtype=np.float64)
        if timestamp.shape != above.shape:
            raise ValueError(f"timestamp must be [N] = {above.shape}, got {timestamp.shape}")
        if not np.isfinite(timestamp).all():  # a partial clock orders nothing reliably: input order, no seconds
            timestamp = None
    return above, label, sequence, timestamp


def _normal_seconds(ts: np.ndarray, normal: np.ndarray, seq_of: np.ndarray, n_seq: int) -> float:
    """Seconds the normal sequences cover: each one's span plus one frame interval (its own median, else pooled)."""
    normal_code = seq_of[normal]
    nts = ts[normal]
    per, pooled = _median_interval(nts, normal_code)
    seqs = np.unique(normal_code)
    t_min = np.full(n_seq, np.inf)
    t_max = np.full(n_seq, -np.inf)
    np.minimum.at(t_min, normal_code, nts)
    np.maximum.at(t_max, normal_code, nts)
    step = np.where(np.isnan(per[seqs]), pooled, per[seqs])
    return float(np.sum(t_max[seqs] - t_min[seqs] + step))


def _outcomes(seq_names, failure, detected, last_pos, positives, first, lead, lead_s) -> list[EventOutcome]:
    """One :class:`EventOutcome` per failure sequence (all arrays are [S], by sequence)."""
    outcomes = []
    for s in np.flatnonzero(failure):
        ok = bool(detected[s])
        outcomes.append(EventOutcome(
            sequence=str(seq_names[s]), frames=int(last_pos[s]) + 1, positives=int(positives[s]), detected=ok,
            first_alarm=int(first[s]) if ok else None, last_pre_intervention=int(last_pos[s]),
            lead_frames=int(lead[s]) if ok else None,
            lead_seconds=float(lead_s[s]) if ok and not math.isnan(lead_s[s]) else None,
        ))  # fmt: skip
    return outcomes
