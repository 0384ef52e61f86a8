"""Where the frames of a ``gaft detect`` run go: small sinks fed by the one frame loop of :mod:`gaft.deploy.detect`.

Every sink has ``start(run)``, ``frame(scored)`` (a batch of frames the detector scored, in input order),
``failed(frame, reason)`` (a frame that could not be scored), ``finish(run) -> dict`` (what it adds to
``summary.json``) and ``close()`` (release files, also after an error). The loop calls them in the order
given; :class:`AlarmSink` comes first, since it fills in the temporal alarm the others read.

- :class:`AlarmSink`: the k-of-n alarm (:class:`gaft.evaluation.events.StreamingAlarm`; the window restarts
  where a manifest's ``sequence`` changes) and its onsets;
- :class:`CsvSink`: ``detections.csv``, flushed after every batch;
- :class:`OverlaySink`: overlays (:mod:`gaft.deploy.overlay`);
- :class:`CountSink`: the counts and the failed frames of the summary (and the warnings about them);
- :class:`ProgressSink`: the progress bar.

The event evaluation (:mod:`gaft.deploy.event_sinks`) and the alarm clips (:mod:`gaft.deploy.clips`) are
sinks too.
"""

from __future__ import annotations

import csv
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from gaft.deploy.frames import Frame, FrameSource
from gaft.deploy.overlay import OverlayWriter, draw_overlay
from gaft.evaluation.events import StreamingAlarm

CSV_NAME = "detections.csv"
CSV_COLUMNS = ("frame", "name", "sequence", "timestamp", "probability", "above", "alarm")
LISTED_UNREADABLE = 1000  # summary.json lists this many unreadable frames (all are counted)
WARNED_UNREADABLE = 20  # and the log names this many


@dataclass
class Run:
    """What the sinks know of the run: its folder, its input, the detector's threshold and the alarm rule."""

    out: Path
    source: FrameSource
    k: int
    n: int
    threshold: float  # the detector's own (on the logit for HazardDetector)
    shown: float  # the probability at the threshold (what overlays and logs show)
    input_size: int
    crop: int
    say: Callable[[str], None]

    @property
    def by_sequence(self) -> bool:
        return bool(self.source.has_sequences)


@dataclass
class Scored:
    """A batch of frames the detector scored (all finite)."""

    frames: list[Frame]
    probability: np.ndarray  # [B] float64
    above: np.ndarray  # [B] bool, the frame alone reaches the threshold
    heatmap: np.ndarray  # [B, h, w] float32 in [0, 1]
    alarm: np.ndarray | None = None  # [B] bool, the temporal alarm (AlarmSink)
    onset: np.ndarray | None = None  # [B] bool, the alarm switches on here (AlarmSink)

    @property
    def sequence(self) -> np.ndarray:
        return np.array([f.sequence for f in self.frames], dtype=str)

    @property
    def timestamp(self) -> np.ndarray:
        return np.array([np.nan if f.timestamp is None else f.timestamp for f in self.frames], dtype=np.float64)


class Sink:
    """Base of the sinks: every method does nothing."""

    def start(self, run: Run) -> None:
        pass

    def frame(self, scored: Scored) -> None:
        pass

    def failed(self, frame: Frame, reason: str) -> None:
        pass

    def finish(self, run: Run) -> dict[str, Any]:
        return {}

    def close(self) -> None:
        pass


class AlarmSink(Sink):
    """The temporal alarm and its onsets, equal to :func:`~gaft.evaluation.events.temporal_alarm` on the stream."""

    def start(self, run: Run) -> None:
        self.alarm = StreamingAlarm(run.k, run.n)
        self.by_sequence = run.by_sequence
        self.last: tuple[bool, str] | None = None  # the previous frame's alarm and sequence

    def frame(self, scored: Scored) -> None:
        seq = scored.sequence
        scored.alarm = alarm = self.alarm(scored.above, seq if self.by_sequence else None)
        before = np.concatenate([[self.last[0] if self.last else False], alarm[:-1]])
        if self.by_sequence:  # a sequence that starts in alarm starts with an onset
            previous = np.concatenate([[self.last[1] if self.last else None], seq[:-1]])
            before &= previous == seq
        scored.onset = alarm & ~before
        self.last = (bool(alarm[-1]), str(seq[-1]))


def _fmt_time(value: float | None) -> str:
    return "" if value is None else repr(float(value))


class CsvSink(Sink):
    """``detections.csv``: rows go to ``.detections.csv.partial`` (flushed per batch), renamed when the run ends.

    A camera run appends to ``detections.csv`` directly: it is a log of every session, ended by stopping it.
    """

    def __init__(self, append: bool = False) -> None:
        self.append = append
        self.handle: TextIO | None = None

    def start(self, run: Run) -> None:
        self.final = run.out / CSV_NAME
        self.partial = self.final if self.append else run.out / f".{CSV_NAME}.partial"
        self.handle = self.partial.open("a" if self.append and self.partial.is_file() else "w", newline="")
        self.writer = csv.writer(self.handle, lineterminator="\n")
        if self.handle.tell() == 0:
            self.writer.writerow(CSV_COLUMNS)

    def frame(self, scored: Scored) -> None:
        self.writer.writerows(
            (f.index, f.name, f.sequence, _fmt_time(f.timestamp), f"{p:.6f}", int(a), int(t))
            for f, p, a, t in zip(scored.frames, scored.probability, scored.above, scored.alarm)
        )
        self.handle.flush()

    def finish(self, run: Run) -> dict[str, Any]:
        self.close()
        if self.partial != self.final:
            os.replace(self.partial, self.final)
        return {"files": {"detections": str(self.final)}}

    def close(self) -> None:
        if self.handle is not None:
            self.handle.close()
            self.handle = None


class OverlaySink(Sink):
    """The heatmap, probability and alarm drawn on every scored frame (PNGs or one MP4)."""

    def __init__(self, mode: str) -> None:
        self.mode = mode
        self.writer: OverlayWriter | None = None

    def start(self, run: Run) -> None:
        self.run = run
        self.writer = OverlayWriter(self.mode, run.out, fps=run.source.fps)

    def frame(self, scored: Scored) -> None:
        r = self.run
        for i, f in enumerate(scored.frames):
            self.writer.write(f.index, draw_overlay(f.rgb, scored.heatmap[i], float(scored.probability[i]),
                                                    bool(scored.alarm[i]), bool(scored.above[i]), r.shown,
                                                    r.input_size, r.crop))

    def finish(self, run: Run) -> dict[str, Any]:
        self.close()
        return {"files": {"overlays": str(self.writer.path)}}

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


class CountSink(Sink):
    """The ``frames`` counts of the summary and the failed frames, listed (the first thousand) and warned about."""

    def start(self, run: Run) -> None:
        self.say = run.say
        self.processed = self.above = self.in_alarm = self.onsets = 0
        self.failures: list[dict[str, Any]] = []
        self.failed_count = 0

    def frame(self, scored: Scored) -> None:
        self.processed += len(scored.frames)
        self.above += int(scored.above.sum())
        self.in_alarm += int(scored.alarm.sum())
        self.onsets += int(scored.onset.sum())

    def failed(self, frame: Frame, reason: str) -> None:
        self.failed_count += 1
        if len(self.failures) < LISTED_UNREADABLE:
            self.failures.append({"frame": frame.index, "name": frame.name, "error": reason})
        if self.failed_count <= WARNED_UNREADABLE:
            self.say(f"gaft detect: skipped frame {frame.index} ({frame.name}): {reason}")
        elif self.failed_count == WARNED_UNREADABLE + 1:
            self.say("gaft detect: more unreadable frames; summary.json lists them")

    def finish(self, run: Run) -> dict[str, Any]:
        out: dict[str, Any] = {
            "frames": {"processed": self.processed, "unreadable": self.failed_count, "above_threshold": self.above,
                       "in_alarm": self.in_alarm, "alarm_onsets": self.onsets},
            "unreadable": self.failures,
        }
        if self.failed_count > len(self.failures):
            out["unreadable_listed"] = len(self.failures)
        return out


class ProgressSink(Sink):
    """A rich progress bar of the frames done (scored or failed) and the rate."""

    def __init__(self, total: int | None, what: str, clock: Callable[[], float]) -> None:
        self.total, self.what, self.clock = total, what, clock
        self.bar = None

    def start(self, run: Run) -> None:
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        columns = [TextColumn(f"detect {self.what}"), BarColumn(), MofNCompleteColumn(),
                   TextColumn("{task.fields[rate]}"), TimeElapsedColumn()]  # fmt: skip
        self.bar = Progress(*columns, transient=False)
        self.bar.start()
        self.task = self.bar.add_task("detect", total=self.total, rate="")
        self.done, self.began = 0, self.clock()

    def _advance(self, frames: int) -> None:
        self.done += frames
        rate = self.done / max(self.clock() - self.began, 1e-9)
        self.bar.update(self.task, advance=frames, rate=f"{rate:.1f} frames/s")

    def frame(self, scored: Scored) -> None:
        self._advance(len(scored.frames))

    def failed(self, frame: Frame, reason: str) -> None:
        self._advance(1)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()
            self.bar = None


def merge_summary(summary: dict[str, Any], part: dict[str, Any]) -> None:
    """Add a sink's part to the summary; dictionaries (``files``, ``frames``) are merged one level deep."""
    for key, value in part.items():
        if isinstance(value, dict) and isinstance(summary.get(key), dict):
            summary[key].update(value)
        else:
            summary[key] = value
