"""``gaft detect``: run a hazard detector over frames, with a temporal alarm, overlays and event-level evaluation.

:func:`detect` reads frames from any :mod:`~gaft.deploy.sources` reader (image files are decoded by a few
threads, a video or a camera by one, ahead of the detector), calls the detector on batches, applies the
k-of-n temporal alarm (:class:`gaft.evaluation.events.StreamingAlarm`; a manifest's window restarts where
its ``sequence`` changes) and writes, in ``OUT``:

- ``detections.csv``: one row per frame the detector saw, ``frame,name,sequence,timestamp,probability,
  above,alarm`` (``frame``: position in the input; ``timestamp``: seconds, empty when unknown; ``above``:
  the frame alone reaches the detector's threshold; ``alarm``: the temporal alarm). Rows are flushed after
  every batch to ``.detections.csv.partial``, which becomes ``detections.csv`` when the run ends (a camera
  run appends to ``detections.csv`` directly: it ends when it is stopped);
- ``summary.json``: input, detector, alarm rule, counts (frames, unreadable frames with their reasons,
  frames above the threshold, frames in alarm, alarm onsets), speed and how the run ended;
- overlays (``--overlay png|mp4``, :mod:`~gaft.deploy.overlay`);
- ``events.json`` with ``evaluate`` (a hazard manifest with labels and sequences): the event-level results
  of :func:`gaft.evaluation.events.evaluate_events` with the same alarm rule, frames ordered by timestamp
  inside each sequence where the manifest gives every frame one (else in manifest order).

An unreadable frame (a missing or corrupt file, a frame the video cannot decode, an image the detector
refuses) is reported, counted, listed in ``summary.json`` and skipped: it is not a row of the CSV and does
not enter the alarm window. It never stops the run. Ctrl-C ends the run cleanly with the frames done so far.

The detector is any object with ``threshold``, ``input_size`` and ``__call__(list of uint8 [H, W, 3]) ->``
a result with ``probability`` [B], ``alarm`` [B] (the frame reaches the threshold: the detector's own rule,
``logit ≥ threshold`` for :class:`gaft.deploy.detector.HazardDetector`) and ``heatmap`` [B, h, w] in [0, 1];
``probability_threshold`` and ``crop`` are used where it has them. Nothing here imports Lightning.
"""

from __future__ import annotations

import csv
import os
import queue
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import cv2
import numpy as np

from gaft.deploy.overlay import OVERLAY_MODES, OverlayWriter, draw_overlay
from gaft.deploy.sources import Frame, FrameSource, Manifest, open_source
from gaft.evaluation.events import StreamingAlarm, alarm_onsets, evaluate_events, parse_alarm
from gaft.io import write_json

CSV_NAME = "detections.csv"
SUMMARY_NAME = "summary.json"
EVENTS_NAME = "events.json"
CSV_COLUMNS = ("frame", "name", "sequence", "timestamp", "probability", "above", "alarm")
DECODE_WORKERS = 4  # most threads decoding image files
READ_AHEAD = 32  # frames decoded ahead of the detector
LISTED_UNREADABLE = 1000  # summary.json lists this many unreadable frames (all are counted)
WARNED_UNREADABLE = 20  # and the log names this many


class DetectError(ValueError):
    """Settings that cannot run (e.g. ``evaluate`` on an input without labels or sequences)."""


@dataclass
class DetectConfig:
    """Settings of one ``gaft detect`` run.

    Args:
        alarm: temporal alarm ``k/n``: alarm when k of the last n frames reach the threshold.
        batch_size: frames per detector call.
        overlay: ``none``, ``png`` (one per frame) or ``mp4``.
        max_frames: stop after this many input frames (a camera runs until Ctrl-C without it).
        evaluate: event-level evaluation (a hazard manifest with labels and sequences).
        progress: show a progress bar.
        decode_workers: threads decoding image files (0: half the CPU cores, 1 to :data:`DECODE_WORKERS`).
    """

    alarm: str = "1/1"
    batch_size: int = 8
    overlay: str = "none"
    max_frames: int | None = None
    evaluate: bool = False
    progress: bool = True
    decode_workers: int = 0

    def __post_init__(self) -> None:
        self.rule = parse_alarm(self.alarm)
        if self.batch_size < 1:
            raise DetectError(f"batch_size must be at least 1, got {self.batch_size}")
        if self.overlay not in OVERLAY_MODES:
            raise DetectError(f"overlay must be one of {', '.join(OVERLAY_MODES)}, got {self.overlay!r}")
        if self.max_frames is not None and self.max_frames < 1:
            raise DetectError(f"max_frames must be at least 1, got {self.max_frames}")


# reading ahead ----------------------------------------------------------------------------------


_DONE = object()


def _threaded(frames: Iterator[Frame], limit: int | None, stop: threading.Event) -> Iterator[Frame]:
    """Frames of a sequential reader (video, camera), read by a background thread a few frames ahead."""
    ahead: queue.Queue = queue.Queue(maxsize=READ_AHEAD)

    def produce() -> None:
        try:
            for count, frame in enumerate(frames, start=1):
                ahead.put(frame)
                if stop.is_set() or (limit is not None and count >= limit):
                    break
            ahead.put(_DONE)
        except BaseException as err:  # handed to the consumer, which raises it
            ahead.put(err)

    worker = threading.Thread(target=produce, name="gaft-detect-reader", daemon=True)
    worker.start()
    try:
        while True:
            item = ahead.get()
            if item is _DONE:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        while worker.is_alive():  # unblock a producer waiting on a full queue
            try:
                ahead.get(timeout=0.05)
            except queue.Empty:
                pass
        worker.join()


def _pooled(readers: Iterator[Callable[[], Frame]], limit: int | None, workers: int) -> Iterator[Frame]:
    """Frames of a file reader, decoded by ``workers`` threads up to :data:`READ_AHEAD` frames ahead, in order."""
    pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="gaft-detect-decode")
    pending: deque = deque()
    try:
        for count, read in enumerate(readers, start=1):
            pending.append(pool.submit(read))
            if len(pending) >= READ_AHEAD:
                yield pending.popleft().result()
            if limit is not None and count >= limit:
                break
        while pending:
            yield pending.popleft().result()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _batches(source: FrameSource, size: int, limit: int | None, stop: threading.Event,
             workers: int) -> Iterator[list[Frame]]:
    """Batches of ``size`` frames in input order, decoded ahead of the detector."""
    readers = getattr(source, "readers", None)
    frames = _pooled(readers(), limit, workers) if readers is not None else _threaded(iter(source), limit, stop)
    batch: list[Frame] = []
    for frame in frames:
        batch.append(frame)
        if len(batch) == size:
            yield batch
            batch = []
    if batch:
        yield batch


# the run ----------------------------------------------------------------------------------------


class _Progress:
    def __init__(self, enabled: bool, total: int | None, what: str) -> None:
        self.bar = None
        if not enabled:
            return
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        columns = [TextColumn(f"detect {what}"), BarColumn(), MofNCompleteColumn(),
                   TextColumn("{task.fields[rate]}"), TimeElapsedColumn()]  # fmt: skip
        self.bar = Progress(*columns, transient=False)
        self.bar.start()
        self.task = self.bar.add_task("detect", total=total, rate="")

    def advance(self, frames: int, rate: float) -> None:
        if self.bar is not None:
            self.bar.update(self.task, advance=frames, rate=f"{rate:.1f} frames/s")

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()


def _call(detector, frames: list[Frame]) -> tuple[list[Frame], Any, list[tuple[Frame, str]]]:
    """Run the detector on readable frames; a frame it refuses (bad input) is retried alone and reported."""
    try:
        return frames, detector([f.rgb for f in frames]), []
    except (ValueError, cv2.error) as err:
        if len(frames) == 1:
            return [], None, [(frames[0], f"the detector refused the frame: {err}")]
    kept, refused, parts = [], [], []
    for f in frames:
        done, result, bad = _call(detector, [f])
        kept += done
        refused += bad
        if result is not None:
            parts.append(result)
    if not parts:
        return [], None, refused
    merged = type("Merged", (), {})()
    for key in ("probability", "alarm", "heatmap"):
        setattr(merged, key, np.concatenate([np.asarray(getattr(p, key)) for p in parts]))
    return kept, merged, refused


def _fmt_time(value: float | None) -> str:
    return "" if value is None else repr(float(value))


def detect(
    detector,
    source: FrameSource | str | int,
    out_dir: str | os.PathLike,
    config: DetectConfig | None = None,
    log: Callable[[str], None] | None = None,
    describe_detector: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Run ``detector`` over ``source`` and write ``OUT`` (see the module docstring); returns the summary.

    Args:
        detector: a :class:`~gaft.deploy.detector.HazardDetector` or any object with its interface.
        source: a reader, or what :func:`gaft.deploy.sources.open_source` opens (path or camera index).
        out_dir: output folder (created).
        config: the run's settings.
        log: where warnings go (unreadable frames); default: stderr.
        describe_detector: what ``summary.json`` records about the detector (e.g. its bundle path).
    """
    cfg = config or DetectConfig()
    say = log or (lambda text: print(text, file=sys.stderr))
    src = source if isinstance(source, FrameSource) else open_source(source, max_frames=cfg.max_frames)
    if cfg.evaluate and not (isinstance(src, Manifest) and src.has_labels and src.has_sequences):
        src.close()
        raise DetectError(
            f"evaluate needs a hazard manifest with 'label' and 'sequence' columns; the input is {src.describe()}"
            + ("" if not isinstance(src, Manifest) else
               " without " + " and ".join(n for n, ok in (("labels", src.has_labels),
                                                          ("sequences", src.has_sequences)) if not ok))
        )
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    k, n = cfg.rule
    threshold = float(detector.threshold)
    # what the overlay and the log show: the probability at the threshold (HazardDetector's is on the logit)
    shown = float(getattr(detector, "probability_threshold", threshold))
    size = int(detector.input_size)
    crop = int(getattr(detector, "crop", 448))
    streaming = StreamingAlarm(k, n)
    by_sequence = src.has_sequences
    camera = src.kind == "camera"
    final = out / CSV_NAME
    partial = final if camera else out / f".{CSV_NAME}.partial"
    overlays = OverlayWriter(cfg.overlay, out, fps=src.fps)
    total = src.total if cfg.max_frames is None else min(src.total or cfg.max_frames, cfg.max_frames)
    bar = _Progress(cfg.progress, total, src.kind)

    seen = 0
    unreadable: list[dict[str, Any]] = []
    unreadable_count = 0
    kept: dict[str, list[np.ndarray]] = {key: [] for key in ("probability", "above", "alarm", "sequence",
                                                             "timestamp", "label")}
    stopped_by = "end of input"
    stop = threading.Event()
    # half the cores at most: the detector's own threads need the rest (oversubscribed OpenMP threads stall)
    workers = cfg.decode_workers or min(DECODE_WORKERS, max(1, (os.cpu_count() or 1) // 2))
    start = time.perf_counter()

    def refuse(frame: Frame, reason: str) -> None:
        nonlocal unreadable_count
        unreadable_count += 1
        if len(unreadable) < LISTED_UNREADABLE:
            unreadable.append({"frame": frame.index, "name": frame.name, "error": reason})
        if unreadable_count <= WARNED_UNREADABLE:
            say(f"gaft detect: skipped frame {frame.index} ({frame.name}): {reason}")
        elif unreadable_count == WARNED_UNREADABLE + 1:
            say("gaft detect: more unreadable frames; summary.json lists them")

    handle: TextIO = partial.open("a" if camera and partial.is_file() else "w", newline="")
    try:
        writer = csv.writer(handle, lineterminator="\n")
        if handle.tell() == 0:
            writer.writerow(CSV_COLUMNS)
        try:
            for batch in _batches(src, cfg.batch_size, cfg.max_frames, stop, workers):
                seen += len(batch)
                for frame in batch:
                    if frame.rgb is None:
                        refuse(frame, frame.error or "unreadable")
                frames, result, refused = _call(detector, [f for f in batch if f.rgb is not None]) \
                    if any(f.rgb is not None for f in batch) else ([], None, [])
                for frame, reason in refused:
                    refuse(frame, reason)
                if frames:
                    prob = np.asarray(result.probability, dtype=np.float64).reshape(-1)
                    above = np.asarray(result.alarm, dtype=bool).reshape(-1)
                    seq = np.array([f.sequence for f in frames], dtype=str)
                    alarm = streaming(above, seq if by_sequence else None)
                    stamps = np.array([np.nan if f.timestamp is None else f.timestamp for f in frames])
                    writer.writerows(
                        (f.index, f.name, f.sequence, _fmt_time(f.timestamp), f"{p:.6f}", int(a), int(t))
                        for f, p, a, t in zip(frames, prob, above, alarm)
                    )
                    handle.flush()
                    for key, value in (("probability", prob), ("above", above), ("alarm", alarm), ("sequence", seq),
                                       ("timestamp", stamps),
                                       ("label", np.array([-1 if f.label is None else f.label for f in frames]))):
                        kept[key].append(value)
                    if overlays.mode != "none":
                        heat = np.asarray(result.heatmap, dtype=np.float32)
                        for i, f in enumerate(frames):
                            overlays.write(f.index, draw_overlay(f.rgb, heat[i], float(prob[i]), bool(alarm[i]),
                                                                 bool(above[i]), shown, size, crop))
                bar.advance(len(batch), seen / max(time.perf_counter() - start, 1e-9))
            if cfg.max_frames is not None and seen >= cfg.max_frames:
                stopped_by = "max_frames"
        except KeyboardInterrupt:
            stopped_by = "interrupted"
        finally:
            stop.set()
            bar.close()
            overlays.close()
    finally:
        handle.close()
        src.close()
    if partial != final:
        os.replace(partial, final)
    seconds = time.perf_counter() - start

    arrays = {key: np.concatenate(v) if v else np.zeros(0) for key, v in kept.items()}
    alarm_all = arrays["alarm"].astype(bool)
    onsets = alarm_onsets(alarm_all, arrays["sequence"] if by_sequence and len(alarm_all) else None)
    processed = int(len(alarm_all))
    summary: dict[str, Any] = {
        "input": {"kind": src.kind, "description": src.describe()},
        "detector": {"threshold": threshold, "probability_threshold": shown, "input_size": size, "crop": crop,
                     **(describe_detector or {})},
        "alarm": {"rule": f"{k}/{n}", "k": k, "n": n,
                  "window": "restarts where the sequence changes" if by_sequence else "over the whole input"},
        "batch_size": cfg.batch_size,
        "frames": {"seen": seen, "processed": processed, "unreadable": unreadable_count,
                   "above_threshold": int(arrays["above"].astype(bool).sum()), "in_alarm": int(alarm_all.sum()),
                   "alarm_onsets": int(onsets.sum())},
        "unreadable": unreadable,
        "stopped_by": stopped_by,
        "seconds": seconds,
        "frames_per_second": seen / seconds if seconds > 0 else None,
        "files": {"detections": str(final), **({"overlays": str(overlays.path)} if overlays.mode != "none" else {})},
    }
    if unreadable_count > len(unreadable):
        summary["unreadable_listed"] = len(unreadable)
    if cfg.evaluate:
        stamps = arrays["timestamp"].astype(np.float64)
        timed = bool(len(stamps)) and bool(np.isfinite(stamps).all())  # seconds need every frame's timestamp
        report = evaluate_events(arrays["above"].astype(bool), arrays["label"].astype(np.int64),
                                 arrays["sequence"].astype(str), stamps if timed else None, k, n)
        events = {
            "alarm": f"{k}/{n}",
            "threshold": threshold,
            "probability_threshold": shown,
            "frames_evaluated": processed,
            "unreadable_frames_left_out": unreadable_count,
            "timestamps": timed,
            "definitions": "gaft.evaluation.events: a failure sequence has a positive frame; it is detected when "
                           "the alarm is on at or before its last positive (pre-intervention) frame; lead = frames "
                           "(seconds) from the first alarm to that frame; a false alarm is an alarm onset on a "
                           "sequence without positives",
            **report.to_dict(),
        }
        write_json(out / EVENTS_NAME, events)
        summary["events"] = {key: events[key] for key in ("events", "detected", "event_recall", "mean_lead_frames",
                                                           "mean_lead_seconds", "false_alarms", "false_alarms_per_1k",
                                                           "false_alarms_per_minute")}
        summary["files"]["events"] = str(out / EVENTS_NAME)
    write_json(out / SUMMARY_NAME, summary, allow_nan=False, default=_json_default)
    return summary


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def format_summary(summary: dict[str, Any]) -> str:
    """Human-readable lines of a :func:`detect` summary."""
    f = summary["frames"]
    rate = summary.get("frames_per_second")
    lines = [
        f"{summary['input']['description']}: {f['processed']} frames detected, {f['unreadable']} unreadable "
        f"skipped ({summary['stopped_by']}; {summary['seconds']:.1f} s" + (f", {rate:.1f} frames/s)" if rate else ")"),
        f"  alarm {summary['alarm']['rule']} at probability {summary['detector']['probability_threshold']:.4f}: "
        f"{f['above_threshold']} frames above, {f['in_alarm']} in alarm, {f['alarm_onsets']} alarm onsets",
    ]
    ev = summary.get("events")
    if ev:
        def show(value, digits):
            return "n/a" if value is None else f"{value:.{digits}f}"

        lines.append(f"  events: {ev['detected']}/{ev['events']} failure sequences alarmed before the intervention "
                     f"(recall {show(ev['event_recall'], 3)}), mean lead {show(ev['mean_lead_frames'], 1)} frames"
                     + (f" / {ev['mean_lead_seconds']:.2f} s" if ev.get("mean_lead_seconds") is not None else ""))
        lines.append(f"  false alarms on normal sequences: {ev['false_alarms']} "
                     f"({show(ev['false_alarms_per_1k'], 2)} per 1,000 frames"
                     + (f", {ev['false_alarms_per_minute']:.2f} per minute)"
                        if ev.get("false_alarms_per_minute") is not None else ")"))
    lines.append("  " + ", ".join(f"{k}: {v}" for k, v in summary["files"].items()))
    return "\n".join(lines)
