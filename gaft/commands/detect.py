"""Run an exported hazard detector over an image folder, a video, a gaft manifest or a camera.

    gaft detect --detector runs/export/gaft_qkv_mlp --input frames/ --out runs/detect/frames
    gaft detect --detector BUNDLE --input drive.mp4 --out runs/detect/drive --overlay mp4 --alarm 3/5
    gaft detect --detector BUNDLE --input HAZARD_DIR --out runs/detect/hazard --evaluate
    gaft detect --detector BUNDLE --input 0 --out runs/detect/live --max_frames 600 --device cuda

``--input`` is an image folder (natural order), a video file (OpenCV), a folder with a ``manifest.csv`` or a
manifest file (hazard or traversal set; ``sequence`` and ``timestamp`` columns are used), or a camera index.
Writes ``OUT/detections.csv`` (frame, name, sequence, timestamp, probability, above, alarm), ``OUT/summary.json``
(counts, unreadable frames, speed), overlays with ``--overlay png|mp4`` and, with ``--evaluate`` on a hazard
manifest, ``OUT/events.json``: per failure sequence whether the alarm fired before the intervention and how
early, event recall, false alarms per 1,000 frames (per minute with timestamps) on normal sequences.
``--alarm k/n`` alarms when k of the last n frames reach the detector's threshold (default 1/1). An
unreadable frame is reported, counted and skipped; Ctrl-C ends the run with what is done.
"""

from __future__ import annotations

HELP = "run an exported hazard detector on images, a video, a manifest or a camera (CSV, overlays, event metrics)"


def add_arguments(parser) -> None:
    from typing import Literal

    parser.add_argument("--detector", required=True, help="detector bundle folder written by 'gaft export'")
    parser.add_argument("--input", required=True, type=str,
                        help="image folder, video file, manifest (file or folder), or camera index (e.g. 0)")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--overlay", type=Literal["none", "png", "mp4"], default="none",
                        help="overlays of heatmap and probability: none, png (one per frame) or mp4")
    parser.add_argument("--alarm", type=str, default="1/1",
                        help="temporal alarm 'k/n': alarm when k of the last n frames reach the threshold")
    parser.add_argument("--batch_size", type=int, default=8, help="frames per detector call")
    parser.add_argument("--device", type=str, default="cpu", help="torch device of the detector (cpu, cuda, cuda:1)")
    parser.add_argument("--evaluate", type=bool, default=False, nargs="?", const=True,
                        help="event-level evaluation of a hazard manifest with labels and sequences (events.json)")
    parser.add_argument("--max_frames", type=int | None, default=None,
                        help="stop after this many input frames (a camera runs until Ctrl-C without it)")
    parser.add_argument("--no_progress", type=bool, default=False, nargs="?", const=True, help="no progress bar")


def run(cfg) -> int:
    import sys

    from gaft.deploy.detect import DetectConfig, DetectError, detect, format_summary
    from gaft.deploy.sources import SourceError, open_source
    from gaft.evaluation.events import AlarmRuleError

    try:
        config = DetectConfig(alarm=cfg.alarm, batch_size=cfg.batch_size, overlay=cfg.overlay,
                              max_frames=cfg.max_frames, evaluate=cfg.evaluate, progress=not cfg.no_progress)
    except AlarmRuleError as err:
        print(f"gaft detect: --alarm: {err}", file=sys.stderr)
        return 2
    except DetectError as err:
        print(f"gaft detect: {err}", file=sys.stderr)
        return 2
    try:
        source = open_source(cfg.input, max_frames=cfg.max_frames)
    except SourceError as err:
        print(f"gaft detect: --input: {err}", file=sys.stderr)
        return 2
    try:
        from gaft.deploy.detector import HazardDetector

        detector = HazardDetector.load(cfg.detector, device=cfg.device)
        summary = detect(detector, source, cfg.out, config, describe_detector={"bundle": str(cfg.detector),
                                                                               "device": cfg.device})
    except DetectError as err:
        print(f"gaft detect: {err}", file=sys.stderr)
        return 2
    finally:
        source.close()
    print(format_summary(summary))
    return 130 if summary["stopped_by"] == "interrupted" and source.kind != "camera" else 0
