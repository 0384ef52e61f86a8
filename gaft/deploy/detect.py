"""``gaft detect``: a hazard detector over frames, with a temporal alarm, overlays, clips and event-level evaluation.

:func:`detect` is one frame loop: it reads frames from any :mod:`~gaft.deploy.sources` reader (image files
decoded by a few threads, a video, a camera or a bag by one, ahead of the detector: :mod:`~gaft.deploy.reading`),
calls the detector on batches, and hands every scored frame, and every frame that could not be scored, to
small sinks (:mod:`~gaft.deploy.sinks`) that write, in ``OUT``:

- ``detections.csv``: one row per frame the detector scored, ``frame,name,sequence,timestamp,probability,
  above,alarm`` (``frame``: position in the input; ``timestamp``: seconds, empty when unknown — a bag's
  header stamps; ``above``: the frame alone reaches the detector's threshold; ``alarm``: the k-of-n temporal
  alarm, whose window restarts where a manifest's ``sequence`` changes). Rows are flushed after every batch
  to ``.detections.csv.partial``, which becomes ``detections.csv`` when the run ends (a camera run appends to
  ``detections.csv`` directly: it ends when it is stopped);
- overlays (``--overlay png|mp4``, :mod:`~gaft.deploy.overlay`); alarm clips (``--clips K``,
  :mod:`~gaft.deploy.clips`);
- ``events.json`` with ``evaluate`` (a hazard manifest with labels and sequences) or ``events`` (a bag and
  the verified interventions of ``gaft data hazard-set``): :mod:`~gaft.deploy.event_sinks`;
- ``summary.json``, written last and atomically, so that it exists only for a run that ended: input,
  detector, alarm rule, counts (frames, unreadable frames with their reasons, frames above the threshold,
  in alarm, alarm onsets), speed, how the run ended and ``failure`` (see below).

The outputs of an earlier run in ``OUT`` are removed first, ``summary.json`` before anything else: a run
killed half-way leaves no summary beside its partial outputs (a camera's ``detections.csv`` is kept: it
is appended to).

A frame that cannot be scored — a missing, corrupt or truncated file, one over the pixel limit, a frame the
video or bag cannot decode, an image the detector refuses, a non-finite probability — is reported, counted,
listed in ``summary.json`` and skipped: it is not a row of the CSV and does not enter the alarm window. It
never stops the run, but a run in which no frame could be scored, or more than half failed, records the
reason in ``summary.json['failure']`` and ``gaft detect`` exits non-zero (a supervisor trusts exit codes).
Ctrl-C ends the run cleanly with the frames done so far.

The detector is any object with ``threshold``, ``input_size`` and ``__call__(list of uint8 [H, W, 3]) ->``
a result with ``probability`` [B], ``alarm`` [B] (the frame reaches the threshold: the detector's own rule,
``logit ≥ threshold`` for :class:`gaft.deploy.detector.HazardDetector`) and ``heatmap`` [B, h, w] in [0, 1]
(``logit`` [B] is checked for finite values where it is there); ``probability_threshold`` and ``crop`` are
used where it has them. Nothing here imports Lightning.
"""

from __future__ import annotations

import math
import os
import shutil
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from gaft.deploy.event_sinks import EVENTS_NAME, BagEvents, ManifestEvents
from gaft.deploy.frames import Frame, FrameSource
from gaft.deploy.overlay import OVERLAY_MODES
from gaft.deploy.reading import DECODE_WORKERS, batches
from gaft.deploy.sinks import (
    CSV_COLUMNS,
    CSV_NAME,
    AlarmSink,
    CountSink,
    CsvSink,
    OverlaySink,
    ProgressSink,
    Run,
    Scored,
    Sink,
    merge_summary,
)
from gaft.deploy.sources import Manifest, open_source
from gaft.errors import UserError
from gaft.evaluation.events import AlarmRuleError, parse_alarm
from gaft.io import write_json

__all__ = ["CSV_COLUMNS", "CSV_NAME", "DetectConfig", "DetectError", "detect", "format_summary", "run_failure"]

SUMMARY_NAME = "summary.json"
OUTPUTS = (SUMMARY_NAME, EVENTS_NAME, f".{CSV_NAME}.partial", "overlays", "overlay.mp4", "clips")  # removed first
MOST_FAILED = 0.5  # a run where more than this share of frames failed has failed


class DetectError(UserError, ValueError):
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
        allow_outside_root: a manifest may name images outside its folder (a shared image store).
        clips: per alarm onset, a clip of this many frames before and after (0: none).
        topic: the image topic when the input is a bag.
        events: verified interventions (``events.csv`` of ``gaft data hazard-set``) to evaluate a bag against.
        window, margin, gap: seconds, the positives and normals of ``events`` (as in ``gaft data hazard-set``).
    """

    alarm: str = "1/1"
    batch_size: int = 8
    overlay: str = "none"
    max_frames: int | None = None
    evaluate: bool = False
    progress: bool = True
    decode_workers: int = 0
    allow_outside_root: bool = False
    clips: int = 0
    topic: str | None = None
    events: str | None = None
    window: float = 4.0
    margin: float = 0.5
    gap: float = 10.0

    def __post_init__(self) -> None:
        problem = None
        try:
            self.rule = parse_alarm(self.alarm)
        except AlarmRuleError as err:
            problem = str(err)
        if problem:  # raised outside the handler: the CLI shows the innermost user error of a chain
            raise DetectError(f"--alarm: {problem}")
        for key, low in (("batch_size", 1), ("max_frames", 1), ("clips", 0)):
            value = getattr(self, key)
            if value is not None and value < low:
                raise DetectError(f"{key} must be at least {low}, got {value}")
        if self.overlay not in OVERLAY_MODES:
            raise DetectError(f"overlay must be one of {', '.join(OVERLAY_MODES)}, got {self.overlay!r}")
        if self.events and not self.topic:
            raise DetectError("--events evaluates a bag against its interventions; give the bag's --topic too "
                              "(a hazard manifest is evaluated with --evaluate)")
        if self.events and self.evaluate:
            raise DetectError("--evaluate (a hazard manifest) and --events (a bag) exclude each other")


# the output folder -------------------------------------------------------------------------------


def prepare_output(out: Path, keep_csv: bool) -> None:
    """Create ``out`` and remove what an earlier run wrote there (the summary first); nothing else is touched."""
    out.mkdir(parents=True, exist_ok=True)
    names = OUTPUTS if keep_csv else (*OUTPUTS, CSV_NAME)
    for name in names:
        path = out / name
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        elif path.exists() or path.is_symlink():
            path.unlink()


# calling the detector ----------------------------------------------------------------------------


def _score(detector, frames: list[Frame]) -> tuple[Scored | None, list[tuple[Frame, str]]]:
    """Run the detector on readable frames; a frame it refuses (bad input) is retried alone and reported."""
    try:
        result = detector([f.rgb for f in frames])
    except (ValueError, cv2.error) as err:
        if len(frames) == 1:
            return None, [(frames[0], f"the detector refused the frame: {err}")]
        parts = [_score(detector, [f]) for f in frames]
        kept = [s for s, _ in parts if s is not None]
        refused = [r for _, bad in parts for r in bad]
        if not kept:
            return None, refused
        return Scored([f for s in kept for f in s.frames], *(np.concatenate([getattr(s, key) for s in kept])
                                                             for key in ("probability", "above", "heatmap"))), refused
    prob = np.asarray(result.probability, dtype=np.float64).reshape(-1)
    finite = np.isfinite(prob)
    logit = getattr(result, "logit", None)
    if logit is not None:
        finite &= np.isfinite(np.asarray(logit, dtype=np.float64).reshape(-1))
    above = np.asarray(result.alarm, dtype=bool).reshape(-1)
    heat = np.asarray(result.heatmap, dtype=np.float32)
    refused = [(f, f"the detector gave a non-finite probability ({prob[i]})")
               for i, f in enumerate(frames) if not finite[i]]
    if not finite.any():
        return None, refused
    kept = [f for i, f in enumerate(frames) if finite[i]]
    return Scored(kept, prob[finite], above[finite], heat[finite]), refused


# the run -----------------------------------------------------------------------------------------


def _sinks(cfg: DetectConfig, src: FrameSource, clock: Callable[[], float]) -> list[Sink]:
    """The sinks of a run, the alarm first (the others read it)."""
    sinks: list[Sink] = [AlarmSink(), CountSink(), CsvSink(append=src.kind == "camera")]
    if cfg.overlay != "none":
        sinks.append(OverlaySink(cfg.overlay))
    if cfg.clips:
        from gaft.deploy.clips import ClipSink

        sinks.append(ClipSink(cfg.clips))
    if cfg.evaluate:
        sinks.append(ManifestEvents())
    if cfg.events:
        sinks.append(BagEvents(cfg.events, src.name, cfg.window, cfg.margin, cfg.gap))
    if cfg.progress:
        total = src.total if cfg.max_frames is None else min(src.total or cfg.max_frames, cfg.max_frames)
        sinks.append(ProgressSink(total, src.kind, clock))
    return sinks


def _loop(detector, src: FrameSource, sinks: list[Sink], cfg: DetectConfig) -> tuple[int, str]:
    """Feed every frame of ``src`` to the sinks; returns (frames seen, how the run ended)."""
    seen, stop = 0, threading.Event()
    # half the cores at most: the detector's own threads need the rest (oversubscribed OpenMP threads stall)
    workers = cfg.decode_workers or min(DECODE_WORKERS, max(1, (os.cpu_count() or 1) // 2))
    try:
        for batch in batches(src, cfg.batch_size, cfg.max_frames, stop, workers):
            seen += len(batch)
            readable = [f for f in batch if f.rgb is not None]
            failed = [(f, f.error or "unreadable") for f in batch if f.rgb is None]
            scored, refused = _score(detector, readable) if readable else (None, [])
            for frame, reason in sorted(failed + refused, key=lambda item: item[0].index):
                for sink in sinks:
                    sink.failed(frame, reason)
            if scored is not None:
                for sink in sinks:
                    sink.frame(scored)
    except KeyboardInterrupt:
        return seen, "interrupted"
    finally:
        stop.set()
    return seen, "max_frames" if cfg.max_frames is not None and seen >= cfg.max_frames else "end of input"


def run_failure(frames: dict[str, int], unreadable: list[dict[str, Any]]) -> str | None:
    """Why a run produced nothing useful (no frame scored, or most failed), or None."""
    seen, failed = frames["seen"], frames["unreadable"]
    if not seen:
        return None
    first = f" (first: {unreadable[0]['name']}: {unreadable[0]['error']})" if unreadable else ""
    if not frames["processed"]:
        return f"no frame could be scored: all {seen} failed{first}"
    if failed > MOST_FAILED * seen:
        return f"most frames failed: {failed} of {seen}{first}"
    return None


def _open(source: FrameSource | str | int, cfg: DetectConfig) -> FrameSource:
    if isinstance(source, FrameSource):
        return source
    return open_source(source, max_frames=cfg.max_frames, allow_outside_root=cfg.allow_outside_root,
                       topic=cfg.topic)


def _check_evaluate(cfg: DetectConfig, src: FrameSource) -> None:
    if cfg.evaluate and not (isinstance(src, Manifest) and src.has_labels and src.has_sequences):
        missing = "" if not isinstance(src, Manifest) else " without " + " and ".join(
            n for n, ok in (("labels", src.has_labels), ("sequences", src.has_sequences)) if not ok)
        raise DetectError("evaluate needs a hazard manifest with 'label' and 'sequence' columns; the input is "
                          f"{src.describe()}{missing}")
    if cfg.events and src.kind != "bag":
        raise DetectError(f"--events evaluates a bag; the input is {src.describe()}")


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
        out_dir: output folder (created; an earlier run's outputs in it are removed).
        config: the run's settings.
        log: where warnings go (unreadable frames); default: stderr.
        describe_detector: what ``summary.json`` records about the detector (e.g. its bundle path).
    """
    cfg = config or DetectConfig()
    src = _open(source, cfg)
    sinks: list[Sink] = []
    try:
        _check_evaluate(cfg, src)
        threshold = float(detector.threshold)
        if not math.isfinite(threshold):  # refused before the first frame, not when the summary is written
            raise DetectError(f"the detector's threshold is {threshold}; expected a finite number (re-export it)")
        # what overlays and logs show: the probability at the threshold (HazardDetector's is on the logit)
        run = Run(Path(out_dir), src, *cfg.rule, threshold, float(getattr(detector, "probability_threshold",
                                                                          threshold)),
                  int(detector.input_size), int(getattr(detector, "crop", 448)),
                  log or (lambda text: print(text, file=sys.stderr)))
        sinks = _sinks(cfg, src, time.perf_counter)
        prepare_output(run.out, keep_csv=src.kind == "camera")
        start = time.perf_counter()
        for sink in sinks:
            sink.start(run)
        seen, stopped_by = _loop(detector, src, sinks, cfg)
        seconds = time.perf_counter() - start
        summary = _summary(run, cfg, seen, stopped_by, seconds, describe_detector)
        for sink in sinks:
            merge_summary(summary, sink.finish(run))
    finally:
        for sink in sinks:
            sink.close()
        src.close()
    summary["failure"] = run_failure(summary["frames"], summary["unreadable"])
    summary = _finite(summary)
    write_json(run.out / SUMMARY_NAME, summary, allow_nan=False, default=_json_default)
    return summary


def _finite(value: Any) -> Any:
    """``value`` with non-finite floats as None (JSON has no NaN; a record may carry one, e.g. an estimate)."""
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    if isinstance(value, float | np.floating) and not math.isfinite(value):
        return None
    return value


def _summary(run: Run, cfg: DetectConfig, seen: int, stopped_by: str, seconds: float,
             describe_detector: dict[str, Any] | None) -> dict[str, Any]:
    """The summary's parts the loop knows; the sinks add theirs."""
    src = run.source
    return {
        "input": {"kind": src.kind, "description": src.describe()},
        "detector": {"threshold": run.threshold, "probability_threshold": run.shown, "input_size": run.input_size,
                     "crop": run.crop, **(describe_detector or {})},
        "alarm": {"rule": f"{run.k}/{run.n}", "k": run.k, "n": run.n,
                  "window": "restarts where the sequence changes" if run.by_sequence else "over the whole input"},
        "batch_size": cfg.batch_size,
        "frames": {"seen": seen},
        "stopped_by": stopped_by,
        "seconds": seconds,
        "frames_per_second": seen / seconds if seconds > 0 else None,
        "files": {},
    }


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def _show(value, digits: int) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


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
    rule = summary["detector"].get("threshold_rule_text")  # how the bundle's threshold was chosen
    if rule:
        lines.append(f"  {rule}")
    ev = summary.get("events")
    if ev:
        lines.append(f"  events: {ev['detected']}/{ev['events']} failure sequences alarmed before the intervention "
                     f"(recall {_show(ev['event_recall'], 3)}), mean lead {_show(ev['mean_lead_frames'], 1)} frames"
                     + (f" / {ev['mean_lead_seconds']:.2f} s" if ev.get("mean_lead_seconds") is not None else ""))
        lines.append(f"  false alarms on normal sequences: {ev['false_alarms']} "
                     f"({_show(ev['false_alarms_per_1k'], 2)} per 1,000 frames"
                     + (f", {ev['false_alarms_per_minute']:.2f} per minute)"
                        if ev.get("false_alarms_per_minute") is not None else ")"))
    lines.append("  " + ", ".join(f"{k}: {v}" for k, v in summary["files"].items()))
    return "\n".join(lines)
