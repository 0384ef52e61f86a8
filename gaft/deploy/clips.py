"""Why did it fire? ``gaft detect --clips K``: a short video of every alarm onset, for review and relabelling.

For each alarm onset (:class:`gaft.deploy.sinks.AlarmSink`) the :class:`ClipSink` keeps the K scored frames
before it and the K after it (fewer where the input, or the manifest's sequence, starts or ends), and writes:

- ``OUT/clips/clip_NNN_frame_IIIIII.mp4`` (OpenCV ``VideoWriter``, ``mp4v``, the source's frame rate or
  10 fps): every frame with the rollout heatmap on the detector's crop (:func:`gaft.deploy.overlay.draw_overlay`)
  above a probability trace of the whole clip — the threshold as a line, the frames in alarm in red, the
  current frame marked;
- ``OUT/clips/clips.jsonl``: one JSON line per clip: its file, the onset's frame, name, time and sequence,
  and per frame its position in the input, name, timestamp, probability and alarm;
- ``OUT/clips/index.md``: a table of the clips (onset, time, sequence, frames, peak probability).

A clip is written once its K frames after the onset are in (or when the run ends); the video goes to a
temporary file renamed into place, the list and the index are written atomically at the end.
"""

from __future__ import annotations

import json
import os
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from gaft.deploy.overlay import DEFAULT_FPS, draw_overlay
from gaft.deploy.sinks import Run, Scored, Sink
from gaft.io import atomic_write

CLIPS_DIR = "clips"
TRACE_HEIGHT = 0.25  # of the frame's height, at least MIN_TRACE pixels
MIN_TRACE = 48
_RED, _GREY, _WHITE, _YELLOW = (0, 0, 255), (90, 90, 90), (255, 255, 255), (0, 215, 255)  # BGR


@dataclass
class _Shot:
    """One scored frame as a clip needs it."""

    index: int
    name: str
    timestamp: float | None
    sequence: str
    rgb: np.ndarray
    heatmap: np.ndarray
    probability: float
    above: bool
    alarm: bool


@dataclass
class _Clip:
    number: int
    onset: _Shot
    shots: list[_Shot] = field(default_factory=list)  # before, the onset, after
    after: int = 0


def draw_trace(width: int, height: int, probability: np.ndarray, alarm: np.ndarray, current: int,
               threshold: float) -> np.ndarray:
    """A BGR uint8 [height, width, 3] plot of the clip's probabilities (0 at the bottom, 1 at the top)."""
    panel = np.zeros((height, width, 3), np.uint8)
    count = len(probability)
    xs = np.linspace(6, width - 7, count) if count > 1 else np.array([width / 2])
    ys = (height - 5) - np.clip(probability, 0, 1) * (height - 10)
    y_thr = int(round((height - 5) - np.clip(threshold, 0, 1) * (height - 10)))
    for x in range(0, width, 8):  # dashed threshold
        cv2.line(panel, (x, y_thr), (min(x + 4, width - 1), y_thr), _GREY, 1)
    points = np.stack([xs, ys], axis=1).round().astype(np.int32)
    cv2.polylines(panel, [points.reshape(-1, 1, 2)], False, _WHITE, 1, cv2.LINE_AA)
    for (x, y), on in zip(points, alarm):
        cv2.circle(panel, (int(x), int(y)), 2, _RED if on else _WHITE, -1)
    cv2.line(panel, (int(points[current][0]), 0), (int(points[current][0]), height - 1), _YELLOW, 1)
    return panel


class ClipSink(Sink):
    """Clips of the K frames before and after every alarm onset (see the module docstring)."""

    def __init__(self, k: int) -> None:
        if k < 1:
            raise ValueError(f"clips needs K >= 1 frames before and after an onset, got {k}")
        self.k = k

    def start(self, run: Run) -> None:
        self.run, self.folder = run, run.out / CLIPS_DIR
        self.folder.mkdir(parents=True, exist_ok=True)
        self.fps = float(run.source.fps) if run.source.fps else DEFAULT_FPS
        self.before: deque[_Shot] = deque(maxlen=self.k)
        self.open: list[_Clip] = []
        self.records: list[dict[str, Any]] = []
        self.started = 0

    def frame(self, scored: Scored) -> None:
        for i, f in enumerate(scored.frames):
            shot = _Shot(f.index, f.name, f.timestamp, f.sequence, f.rgb, scored.heatmap[i],
                         float(scored.probability[i]), bool(scored.above[i]), bool(scored.alarm[i]))
            if self.before and self.before[-1].sequence != shot.sequence:  # a clip stays inside its sequence
                self.before.clear()
                self._end_all()
            for clip in list(self.open):
                clip.shots.append(shot)
                clip.after += 1
                if clip.after == self.k:
                    self._write(clip)
            if scored.onset[i]:
                self.started += 1
                self.open.append(_Clip(self.started, shot, [*self.before, shot]))
            self.before.append(shot)

    def _end_all(self) -> None:
        for clip in list(self.open):
            self._write(clip)

    def _write(self, clip: _Clip) -> None:
        self.open.remove(clip)
        name = f"clip_{clip.number:03d}_frame_{clip.onset.index:06d}.mp4"
        self._video(clip, self.folder / name)
        o = clip.onset
        self.records.append({
            "clip": name, "onset_frame": o.index, "onset_name": o.name, "time": o.timestamp, "sequence": o.sequence,
            "frames": [s.index for s in clip.shots], "names": [s.name for s in clip.shots],
            "timestamps": [s.timestamp for s in clip.shots],
            "probabilities": [round(s.probability, 6) for s in clip.shots], "alarm": [s.alarm for s in clip.shots],
        })

    def _video(self, clip: _Clip, path: Path) -> None:
        """The clip's frames, overlay above trace, written to a temporary MP4 renamed into place."""
        r = self.run
        prob = np.array([s.probability for s in clip.shots])
        alarm = np.array([s.alarm for s in clip.shots])
        first = clip.shots[0].rgb
        width, height = int(first.shape[1]), int(first.shape[0])
        trace = max(MIN_TRACE, int(round(height * TRACE_HEIGHT)))
        tmp = path.with_name(f".{path.stem}.partial.mp4")
        writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), self.fps, (width, height + trace))
        if not writer.isOpened():
            raise OSError(f"{path}: OpenCV cannot write an MP4 (mp4v) here")
        try:
            for j, s in enumerate(clip.shots):
                bgr = draw_overlay(s.rgb, s.heatmap, s.probability, s.alarm, s.above, r.shown, r.input_size, r.crop)
                if bgr.shape[:2] != (height, width):
                    bgr = cv2.resize(bgr, (width, height), interpolation=cv2.INTER_AREA)
                writer.write(np.concatenate([bgr, draw_trace(width, trace, prob, alarm, j, r.shown)], axis=0))
        finally:
            writer.release()
        os.replace(tmp, path)

    def finish(self, run: Run) -> dict[str, Any]:
        self._end_all()
        self.records.sort(key=lambda rec: rec["onset_frame"])
        atomic_write(self.folder / "clips.jsonl", "".join(json.dumps(rec) + "\n" for rec in self.records))
        index = atomic_write(self.folder / "index.md", self._index())
        return {"clips": {"count": len(self.records), "frames_before_after": self.k},
                "files": {"clips": str(index)}}

    def _index(self) -> str:
        lines = [f"# Alarm clips: {self.run.source.describe()}", "",
                 f"{len(self.records)} alarm onset(s); each clip shows up to {self.k} frames before and after the "
                 f"onset, the rollout heatmap and the probability trace (threshold p = {self.run.shown:.4f}).", "",
                 "| clip | onset frame | name | time (s) | sequence | frames | peak probability |",
                 "|---|---|---|---|---|---|---|"]
        for rec in self.records:
            time = "" if rec["time"] is None else f"{rec['time']:.3f}"
            lines.append(f"| [{rec['clip']}]({rec['clip']}) | {rec['onset_frame']} | {rec['onset_name']} | {time} | "
                         f"{rec['sequence']} | {len(rec['frames'])} | {max(rec['probabilities']):.3f} |")
        return "\n".join(lines) + "\n"
