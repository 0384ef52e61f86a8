"""Verified interventions (``events.csv``) → hazard windows and normal stretches; candidate events from a topic.

``events.csv``::

    bag,time,scenario[,note]
    run3,1700000123.250000000,log
    run3,1700000190.5,protrusion

``bag`` is the bag's name (file stem or ROS 2 folder name; ``run3.bag`` works too), ``time`` the moment a
person took over, in seconds on the clock of the images' stamps (the ``timestamp`` column of gaft's
manifests), and ``scenario`` the hazard morphology. Further columns are kept for people and ignored.

Frames whose time lies in ``[time − window, time − margin]`` are positives of the event's scenario;
frames at least ``gap`` seconds from every event of their bag are normals, taken every ``normal_every``
seconds. The paper's failures are intervention-verified, so candidates proposed from a teleop, joystick
or mode topic (:func:`proposal_value`, :func:`activity_onsets`, :func:`value_changes`) are written with an
empty scenario, which :func:`read_events` refuses until a person has checked each line and named it.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gaft.data.bags.errors import BagError
from gaft.data.bags.sync import NS, parse_seconds, stamp_text, subsample
from gaft.io import atomic_write

EVENT_COLUMNS = ("bag", "time", "scenario")


class EventsError(BagError):
    """Problems of an events.csv file, each with its line."""


@dataclass(frozen=True)
class Event:
    """One verified intervention: where, when (ns) and which hazard; ``line`` of events.csv."""

    bag: str
    time_ns: int
    scenario: str
    line: int


def bag_key(name: str) -> str:
    """The bag name an events.csv value refers to: ``run3``, ``run3.bag``, ``logs/run3/`` → ``run3``."""
    key = Path(name.strip().rstrip("/")).name
    return key[: -len(".bag")] if key.endswith(".bag") else key


def read_events(path: str | Path) -> list[Event]:
    """Read and validate ``events.csv``; raises :class:`EventsError` listing every problem with its line."""
    path = Path(path)
    if not path.is_file():
        raise EventsError(f"events file {path} does not exist")
    problems: list[str] = []
    events: list[Event] = []
    with path.open(newline="", encoding="utf-8-sig") as handle:
        reader = csv.reader(handle)
        header = [h.strip() for h in next(reader, [])]
        missing = [c for c in EVENT_COLUMNS if c not in header]
        if missing:
            raise EventsError(f"{path}:1: header must name bag,time,scenario (missing: {', '.join(missing)}; got "
                              f"{','.join(header) or 'an empty file'})")
        col = {c: header.index(c) for c in EVENT_COLUMNS}
        seen: dict[tuple[str, int], int] = {}
        for values in reader:
            line = reader.line_num
            if not any(v.strip() for v in values) or values[0].lstrip().startswith("#"):
                continue
            if len(values) < len(header):
                problems.append(f"{path}:{line}: {len(values)} fields, expected {len(header)}")
                continue
            bag, time, scenario = (values[col[c]].strip() for c in EVENT_COLUMNS)
            ok = True
            if not bag:
                problems.append(f"{path}:{line}: empty bag")
                ok = False
            try:
                time_ns = parse_seconds(time)
            except ValueError:
                problems.append(f"{path}:{line}: time {time!r} is not a number of seconds")
                ok = False
            if not scenario:
                problems.append(f"{path}:{line}: empty scenario: a proposed event must be verified by a person and "
                                "named (e.g. log, protrusion) before it is used; delete the line if it was no "
                                "intervention")
                ok = False
            if not ok:
                continue
            key = (bag_key(bag), time_ns)
            if key in seen:
                problems.append(f"{path}:{line}: the same event as line {seen[key]} ({bag} at {time})")
                continue
            seen[key] = line
            events.append(Event(bag_key(bag), time_ns, scenario, line))
    if not events and not problems:
        problems.append(f"{path}: no events listed")
    if problems:
        raise EventsError(f"{len(problems)} problem(s) in {path}:\n  " + "\n  ".join(problems))
    return events


def check_events(events: Sequence[Event], bags: Sequence[str], window_ns: int, margin_ns: int,
                 path: str | Path) -> None:
    """Refuse events of bags not given, overlapping windows in one bag, and fewer than two scenarios."""
    problems = []
    known = set(bags)
    for event in events:
        if event.bag not in known:
            problems.append(f"{path}:{event.line}: bag {event.bag!r} is not among the bags given "
                            f"({', '.join(sorted(known))})")
    by_bag: dict[str, list[Event]] = {}
    for event in events:
        by_bag.setdefault(event.bag, []).append(event)
    for bag_events in by_bag.values():
        bag_events.sort(key=lambda e: e.time_ns)
        for before, after in zip(bag_events, bag_events[1:]):
            if after.time_ns - window_ns <= before.time_ns - margin_ns:
                problems.append(f"{path}:{after.line}: its window overlaps that of line {before.line} (bag "
                                f"{after.bag}, {(after.time_ns - before.time_ns) / NS:g} s apart, window "
                                f"{window_ns / NS:g} s); merge the two events or shorten --window")
    scenarios = sorted({e.scenario for e in events})
    if len(scenarios) < 2:
        problems.append(f"{path}: LOSO needs events of at least two scenarios, found {scenarios}")
    if problems:
        raise EventsError(f"{len(problems)} problem(s) in {path}:\n  " + "\n  ".join(problems))


# selecting frames (pure) ----------------------------------------------------------------------------------


def window_members(stamps: np.ndarray, event_ns: int, window_ns: int, margin_ns: int) -> np.ndarray:
    """Indices of ``stamps`` [N] in ``[event − window, event − margin]`` (both ends included), ascending."""
    stamps = np.asarray(stamps, dtype=np.int64)
    inside = (stamps >= event_ns - window_ns) & (stamps <= event_ns - margin_ns)
    found = np.flatnonzero(inside)
    return found[np.argsort(stamps[found], kind="stable")]


def normal_members(stamps: np.ndarray, event_ns: Sequence[int], gap_ns: int,
                   every_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """Normal frames: ``(indices into stamps [N], stretch of each)``, ascending in time.

    A frame is eligible when it is at least ``gap_ns`` from every event; a stretch is the run of eligible
    frames between two events (stretch k lies after k events). Within a stretch one frame is kept every
    ``every_ns`` (:func:`gaft.data.bags.sync.subsample`).
    """
    stamps = np.asarray(stamps, dtype=np.int64)
    events = np.sort(np.asarray(event_ns, dtype=np.int64))
    order = np.argsort(stamps, kind="stable")
    t = stamps[order]
    stretch = np.searchsorted(events, t, side="right")  # [N] events at or before each frame
    if events.size:
        before = events[np.clip(stretch - 1, 0, events.size - 1)]
        after = events[np.clip(stretch, 0, events.size - 1)]
        eligible = (np.abs(t - before) >= gap_ns) & (np.abs(after - t) >= gap_ns)  # the nearest events are these
    else:
        eligible = np.ones(t.size, dtype=bool)
    keep_idx, keep_stretch = [], []
    for s in np.unique(stretch[eligible]):  # a loop over stretches, not frames
        members = np.flatnonzero(eligible & (stretch == s))
        chosen = members[subsample(t[members], 1, NS / every_ns)]
        keep_idx.append(order[chosen])
        keep_stretch.append(np.full(chosen.size, s, dtype=np.int64))
    if not keep_idx:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty
    return np.concatenate(keep_idx), np.concatenate(keep_stretch)


# candidate events -----------------------------------------------------------------------------------------

ACTIVITY_TYPES = ("sensor_msgs/msg/Joy", "geometry_msgs/msg/Twist", "geometry_msgs/msg/TwistStamped")
MODE_TYPES = tuple(f"std_msgs/msg/{t}" for t in ("Bool", "String", "Int8", "Int16", "Int32", "Int64", "UInt8",
                                                  "UInt16", "UInt32", "UInt64", "Byte", "Char"))
PROPOSAL_TYPES = ACTIVITY_TYPES + MODE_TYPES


def proposal_value(msg: object, msgtype: str, deadzone: float) -> bool | str:
    """A message's meaning for proposals: activity (bool) for joystick and velocity commands, the mode value
    (as text) for a mode topic. Joy: any axis beyond ``deadzone`` or any button pressed; Twist: any velocity
    component beyond ``deadzone``."""
    if msgtype == "sensor_msgs/msg/Joy":
        axes, buttons = np.asarray(msg.axes, dtype=np.float64), np.asarray(msg.buttons)
        return bool(np.any(np.abs(axes) > deadzone) or np.any(buttons != 0))
    if msgtype in ("geometry_msgs/msg/Twist", "geometry_msgs/msg/TwistStamped"):
        twist = msg.twist if msgtype.endswith("TwistStamped") else msg
        values = [twist.linear.x, twist.linear.y, twist.linear.z, twist.angular.x, twist.angular.y, twist.angular.z]
        return bool(np.any(np.abs(np.asarray(values, dtype=np.float64)) > deadzone))
    value = msg.data
    return str(value).lower() if isinstance(value, (bool, np.bool_)) else str(value)


def activity_onsets(stamps: np.ndarray, active: np.ndarray, quiet_ns: int) -> np.ndarray:
    """Indices of the messages that start activity after at least ``quiet_ns`` without any (the first too)."""
    stamps = np.asarray(stamps, dtype=np.int64)
    hits = np.flatnonzero(np.asarray(active, dtype=bool))
    if hits.size == 0:
        return hits
    starts = np.ones(hits.size, dtype=bool)
    starts[1:] = np.diff(stamps[hits]) >= quiet_ns
    return hits[starts]


def value_changes(values: Sequence[str], to_value: str | None = None) -> np.ndarray:
    """Indices where a mode value differs from the message before it (only changes into ``to_value`` if given)."""
    values = np.asarray([str(v) for v in values])
    if values.size < 2:
        return np.zeros(0, dtype=np.int64)
    changed = np.flatnonzero(values[1:] != values[:-1]) + 1
    if to_value is not None:
        changed = changed[values[changed] == str(to_value)]
    return changed


@dataclass(frozen=True)
class Candidate:
    """A proposed event for a person to verify: bag, time (ns), and what was seen."""

    bag: str
    time_ns: int
    note: str


def write_candidates(path: str | Path, candidates: Sequence[Candidate]) -> Path:
    """Write candidates as an events.csv with an empty scenario column (atomically)."""
    buffer = io.StringIO()
    out = csv.writer(buffer, lineterminator="\n")
    out.writerow(["bag", "time", "scenario", "note"])
    for c in sorted(candidates, key=lambda c: (c.bag, c.time_ns)):
        out.writerow([c.bag, stamp_text(c.time_ns), "", c.note])
    return atomic_write(path, buffer.getvalue())
