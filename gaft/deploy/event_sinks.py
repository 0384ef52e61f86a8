"""Event-level evaluation of a ``gaft detect`` run (``events.json``): against a hazard manifest or a bag's events.

Both sinks collect, per scored frame, whether it reaches the threshold, its label and its sequence, and at
the end run :func:`gaft.evaluation.events.evaluate_events` with the run's alarm rule (the window restarts
per sequence), frames ordered by timestamp inside each sequence where every frame has one.

- :class:`ManifestEvents` (``--evaluate``): labels and sequences are the manifest's columns.
- :class:`BagEvents` (``--events events.csv`` with a bag): the verified interventions of
  ``gaft data hazard-set`` (:mod:`gaft.data.bags.events`, the same file format and the same rule): frames
  whose stamp lies in ``[time − window, time − margin]`` of an event are positives of a sequence
  ``<bag>_<scenario>_<k>``; frames at least ``gap`` seconds from every event are normals, one sequence per
  stretch between events (``<bag>_normal_<k>``), every frame (detection sees them all; the hazard set
  keeps one every ``--normal_every`` seconds); frames in between are detected but not evaluated.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from gaft.deploy.sinks import Run, Scored, Sink
from gaft.evaluation.events import evaluate_events
from gaft.io import write_json

EVENTS_NAME = "events.json"
DEFINITIONS = ("gaft.evaluation.events: a failure sequence has a positive frame; it is detected when the alarm is "
               "on at or before its last positive (pre-intervention) frame; lead = frames (seconds) from the first "
               "alarm to that frame; a false alarm is an alarm onset on a sequence without positives")
SUMMARY_KEYS = ("events", "detected", "event_recall", "mean_lead_frames", "mean_lead_seconds", "false_alarms",
                "false_alarms_per_1k", "false_alarms_per_minute")


def write_events(run: Run, above: np.ndarray, label: np.ndarray, sequence: np.ndarray, stamps: np.ndarray,
                 unreadable: int, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """Evaluate the frames, write ``events.json``; returns the summary's part."""
    timed = bool(len(stamps)) and bool(np.isfinite(stamps).all())  # seconds need every frame's timestamp
    report = evaluate_events(above, label, sequence, stamps if timed else None, run.k, run.n)
    events = {"alarm": f"{run.k}/{run.n}", "threshold": run.threshold, "probability_threshold": run.shown,
              "frames_evaluated": int(len(above)), "unreadable_frames_left_out": unreadable, "timestamps": timed,
              **(extra or {}), "definitions": DEFINITIONS, **report.to_dict()}
    path = write_json(run.out / EVENTS_NAME, events)
    return {"events": {key: events[key] for key in SUMMARY_KEYS}, "files": {"events": str(path)}}


class _Collect(Sink):
    """Collects ``above``, sequence and timestamp of every scored frame, and counts the failed ones."""

    def start(self, run: Run) -> None:
        self.parts: dict[str, list[np.ndarray]] = {"above": [], "label": [], "sequence": [], "timestamp": []}
        self.unreadable = 0

    def frame(self, scored: Scored) -> None:
        self.parts["above"].append(scored.above)
        self.parts["label"].append(np.array([-1 if f.label is None else f.label for f in scored.frames]))
        self.parts["sequence"].append(scored.sequence)
        self.parts["timestamp"].append(scored.timestamp)

    def failed(self, frame, reason: str) -> None:
        self.unreadable += 1

    def arrays(self) -> dict[str, np.ndarray]:
        return {key: np.concatenate(v) if v else np.zeros(0) for key, v in self.parts.items()}


class ManifestEvents(_Collect):
    """``--evaluate``: the manifest's labels and sequences."""

    def finish(self, run: Run) -> dict[str, Any]:
        a = self.arrays()
        return write_events(run, a["above"].astype(bool), a["label"].astype(np.int64), a["sequence"].astype(str),
                            a["timestamp"].astype(np.float64), self.unreadable)


class BagEvents(_Collect):
    """``--events events.csv`` on a bag: labels and sequences from the verified interventions (module docstring)."""

    def __init__(self, events_path: str | Path, bag: str, window: float = 4.0, margin: float = 0.5,
                 gap: float = 10.0) -> None:
        from gaft.data.bags.events import EventsError, bag_key, read_events
        from gaft.data.bags.sync import NS

        if not (window > 0 and 0 <= margin < window and gap >= window):
            raise EventsError(f"--window {window}, --margin {margin}, --gap {gap}: expected window > 0, "
                              "0 <= margin < window and gap >= window")
        self.path, self.bag = Path(events_path), bag_key(bag)
        every = read_events(self.path)
        self.events = sorted((e for e in every if e.bag == self.bag), key=lambda e: e.time_ns)
        if not self.events:
            names = ", ".join(sorted({e.bag for e in every}))
            raise EventsError(f"{self.path}: no event of bag {self.bag!r} (its events are of: {names})")
        self.window_ns, self.margin_ns, self.gap_ns = (int(round(v * NS)) for v in (window, margin, gap))
        self.settings = {"events_file": str(self.path), "bag": self.bag, "window": window, "margin": margin,
                         "gap": gap}

    def frame(self, scored: Scored) -> None:
        super().frame(scored)
        self.parts.setdefault("ns", []).append(np.array([f.stamp_ns for f in scored.frames], dtype=np.int64))

    def labelled(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rows of the evaluated frames, their label, their sequence), from the stamps and the events."""
        from gaft.data.bags.events import normal_members, window_members

        ns = np.concatenate(self.parts.get("ns", [np.zeros(0, np.int64)]))
        rows, labels, names = [], [], []
        for k, event in enumerate(self.events, 1):
            members = window_members(ns, event.time_ns, self.window_ns, self.margin_ns)
            rows.append(members)
            labels.append(np.ones(members.size, np.int64))
            names += [f"{self.bag}_{event.scenario}_{k:02d}"] * members.size
        normals, stretch = normal_members(ns, [e.time_ns for e in self.events], self.gap_ns, 1)
        rows.append(normals)
        labels.append(np.zeros(normals.size, np.int64))
        names += [f"{self.bag}_normal_{int(s):02d}" for s in stretch]
        return np.concatenate(rows), np.concatenate(labels), np.array(names, dtype=str)

    def finish(self, run: Run) -> dict[str, Any]:
        a = self.arrays()
        rows, label, sequence = self.labelled()
        per_event = []
        for k, e in enumerate(self.events, 1):
            name = f"{self.bag}_{e.scenario}_{k:02d}"
            per_event.append({"line": e.line, "time": e.time_ns / 1e9, "scenario": e.scenario, "sequence": name,
                              "frames": int((sequence == name).sum())})
        extra = {**self.settings, "frames_detected": int(len(a["above"])), "interventions": per_event}
        return write_events(run, a["above"].astype(bool)[rows], label, sequence, a["timestamp"][rows],
                            self.unreadable, extra)
