"""Run an exported hazard detector over an image folder, a video, a gaft manifest, a camera or a ROS bag.

    gaft detect --detector runs/export/gaft_qkv_mlp --input frames/ --out runs/detect/frames
    gaft detect --detector BUNDLE --input drive.mp4 --out runs/detect/drive --overlay mp4 --alarm 3/5
    gaft detect --detector BUNDLE --input HAZARD_DIR --out runs/detect/hazard --evaluate --clips 8
    gaft detect --detector BUNDLE --input run3.bag --topic /camera/color/image_raw --events events.csv --out OUT
    gaft detect --detector BUNDLE --input 0 --out runs/detect/live --max_frames 600 --device cuda

``--input`` is an image folder (natural order), a video file (OpenCV), a folder with a ``manifest.csv`` or a
manifest file (hazard or traversal set; ``sequence`` and ``timestamp`` columns are used; paths stay inside
the manifest's folder unless ``--allow_outside_root true``), a ROS 1 ``.bag`` or ROS 2 bag folder with
``--topic`` (``sensor_msgs/Image`` or ``CompressedImage``; header stamps become the timestamps), or a
camera index. Writes ``OUT/detections.csv`` (frame, name, sequence, timestamp, probability, above, alarm),
``OUT/summary.json`` (counts, unreadable frames, speed; written last), overlays with ``--overlay png|mp4``,
``OUT/clips/`` with ``--clips K`` (per alarm onset an MP4 of the K frames before and after, a JSON line and
an index page) and, with ``--evaluate`` on a hazard manifest or ``--events events.csv`` on a bag,
``OUT/events.json``: per failure sequence whether the alarm fired before the intervention and how early,
event recall, false alarms per 1,000 frames (per minute with timestamps) on normal sequences.
``--alarm k/n`` alarms when k of the last n frames reach the detector's threshold (default 1/1). An
unreadable frame is reported, counted and skipped; a run in which no frame could be scored, or most
failed, exits 1 with the reason; Ctrl-C ends the run with what is done (exit 130).
"""

from __future__ import annotations

HELP = "run an exported hazard detector on images, a video, a manifest, a bag or a camera (CSV, clips, events)"


def add_arguments(parser) -> None:
    from typing import Literal

    parser.add_argument("--detector", required=True, help="detector bundle folder written by 'gaft export'")
    parser.add_argument("--input", required=True, type=str,
                        help="image folder, video file, manifest (file or folder), bag (with --topic), or camera index")
    parser.add_argument("--out", required=True, help="output folder (an earlier run's outputs in it are replaced)")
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
    parser.add_argument("--allow_outside_root", type=bool, default=False, nargs="?", const=True,
                        help="a manifest may name images outside its folder (absolute paths, '..')")
    parser.add_argument("--clips", type=int, default=0,
                        help="per alarm onset, an MP4 clip of this many frames before and after (0: none)")
    parser.add_argument("--topic", type=str | None, default=None,
                        help="image topic of a bag input (sensor_msgs/Image or CompressedImage)")
    parser.add_argument("--events", type=str | None, default=None,
                        help="verified interventions (events.csv of 'gaft data hazard-set') to evaluate a bag against")
    parser.add_argument("--window", type=float, default=4.0,
                        help="with --events: seconds before an intervention where its positives start")
    parser.add_argument("--margin", type=float, default=0.5,
                        help="with --events: seconds just before an intervention left out")
    parser.add_argument("--gap", type=float, default=10.0,
                        help="with --events: normals are at least this many seconds from every intervention")


def run(cfg) -> int:
    import sys

    from gaft.deploy.detect import DetectConfig, detect, format_summary
    from gaft.deploy.sources import SourceError, open_source

    config = DetectConfig(alarm=cfg.alarm, batch_size=cfg.batch_size, overlay=cfg.overlay, max_frames=cfg.max_frames,
                          evaluate=cfg.evaluate, progress=not cfg.no_progress,
                          allow_outside_root=cfg.allow_outside_root, clips=cfg.clips, topic=cfg.topic,
                          events=cfg.events, window=cfg.window, margin=cfg.margin, gap=cfg.gap)
    source, problem = None, None
    try:
        source = open_source(cfg.input, max_frames=cfg.max_frames, allow_outside_root=cfg.allow_outside_root,
                             topic=cfg.topic)
    except SourceError as err:
        problem = str(err)
    if problem:  # the option the input came from; raised outside the handler, so the CLI shows this message
        raise SourceError(f"--input: {problem}")
    try:
        from gaft.deploy.detector import HazardDetector

        detector = HazardDetector.load(cfg.detector, device=cfg.device)
        for warning in (getattr(detector, "record", None) or {}).get("provenance", {}).get("warnings", []):
            print(f"gaft detect: warning: {warning}", file=sys.stderr)  # once, before the frames
        summary = detect(detector, source, cfg.out, config, describe_detector=_describe(detector, cfg))
    finally:
        source.close()
    print(format_summary(summary))
    if summary["stopped_by"] == "interrupted" and source.kind != "camera":
        return 130
    if summary.get("failure"):
        print(f"gaft detect: the run failed: {summary['failure']}; see {cfg.out}/summary.json", file=sys.stderr)
        return 1
    return 0


def _describe(detector, cfg) -> dict:
    """What summary.json records about the detector: the bundle, the device and how its threshold was chosen."""
    from gaft.deploy import bundle

    out = {"bundle": str(cfg.detector), "device": cfg.device}
    if hasattr(detector, "threshold_rule"):  # the bundle's record of the rule (None for older probes)
        rule = detector.threshold_rule
        out["threshold_rule"] = rule
        describe = getattr(bundle, "describe_threshold_rule", None)
        if describe is not None:
            out["threshold_rule_text"] = describe(rule)
    return out
