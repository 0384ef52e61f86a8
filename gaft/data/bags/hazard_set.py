"""ROS bags + verified interventions → the Stage 2 hazard set (``gaft data hazard-set``).

::

    OUT/manifest.csv              path,label,scenario,sequence,frame_id,timestamp
    OUT/images/<bag>/<frame>.png  colour (PNG, or the recorded JPEG as it is with rgb_format auto)
    OUT/hazard_set.json           settings, events file, counts per event and bag

Each event of ``events.csv`` (:mod:`gaft.data.bags.events`) gives the positives of its scenario, one
``sequence`` per event (``<bag>_<scenario>_<n>``); normals come from the stretches of each bag at least
``gap`` seconds from every event, one ``sequence`` per stretch (``<bag>_normal_<k>``). Every bag is scanned
and every event checked before a file is written; the manifest is validated like any hazard set at the
end. Resumable (images already written are kept); a rerun with other image settings is refused unless
``overwrite``. :func:`propose_events` reads a teleop, joystick or mode topic and writes candidate events
with an empty scenario, for a person to verify.
"""

from __future__ import annotations

import csv
import io
import json
import shutil
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from gaft.data.bags.errors import BagError, where
from gaft.data.bags.events import (
    ACTIVITY_TYPES,
    PROPOSAL_TYPES,
    Candidate,
    EventsError,
    activity_onsets,
    check_events,
    normal_members,
    proposal_value,
    read_events,
    value_changes,
    window_members,
)
from gaft.data.bags.reader import (
    BagSource,
    deserialize,
    header_ns,
    open_bag,
    resolve_bag,
    topic_connections,
    unique_names,
    walk,
)
from gaft.data.bags.scan import COLOUR, BagScan, TopicRequest, output_camera, scan_bag, selected_images
from gaft.data.bags.sync import NS, first_of_each_stamp, stamp_text
from gaft.data.bags.writer import FrameJob, ProgressBar, frame_pool, run_jobs
from gaft.io import atomic_write, write_json

MANIFEST = "manifest.csv"
IMAGES_DIR = "images"
RECORD = "hazard_set.json"
RECORD_FORMAT = 1


@dataclass
class HazardSetConfig:
    """Settings of ``gaft data hazard-set``: the colour topic, the windows around events and normal sampling.

    Args:
        rgb_topic: colour images: sensor_msgs/Image (rgb8, bgr8, rgba8, bgra8, mono8) or a JPEG/PNG CompressedImage.
        window: seconds before an intervention where the positives start (frames in [time - window, time - margin]).
        margin: seconds just before an intervention left out (the person is already taking over).
        gap: normals are at least this many seconds from every event of their bag (at least the window).
        normal_every: seconds between two normal frames.
        positive_every: keep every N-th frame of a pre-intervention window.
        stamp: a message's time: its header stamp (when the sensor took it) or when the bag recorded it.
        rgb_format: image files: png (lossless), jpeg, or auto (JPEG messages copied as they are, else PNG).
        jpeg_quality: JPEG quality (1-100) when images are encoded as JPEG.
        camera_info_topic: CameraInfo of the colour camera; needed only with undistort.
        undistort: undistort the images with OpenCV, as gaft data import-bag does for the Stage 1 frames.
        workers: processes that decode and write images (1: this process).
        overwrite: rebuild a set that was written with other image settings (its images are removed).
    """

    rgb_topic: str
    window: float = 4.0
    margin: float = 0.5
    gap: float = 10.0
    normal_every: float = 1.0
    positive_every: int = 1
    stamp: Literal["header", "bag"] = "header"
    rgb_format: Literal["auto", "png", "jpeg"] = "auto"
    jpeg_quality: int = 95
    camera_info_topic: str | None = None
    undistort: bool = False
    workers: int = 1
    overwrite: bool = False

    def image_settings(self) -> dict:
        """The values that decide the content of an image file (the selection may change freely)."""
        keys = ("rgb_topic", "rgb_format", "jpeg_quality", "undistort", "camera_info_topic")
        values = asdict(self)
        return {k: values[k] for k in keys}

    def check(self) -> None:
        problems = []
        if not self.window > 0:
            problems.append(f"--window must be > 0 seconds, got {self.window}")
        if not 0 <= self.margin < self.window:
            problems.append(f"--margin must be in [0, window) = [0, {self.window}), got {self.margin}")
        if not self.gap >= self.window:
            problems.append(f"--gap must be at least --window ({self.window} s), so that no normal lies in a "
                            f"window, got {self.gap}")
        if not self.normal_every > 0:
            problems.append(f"--normal_every must be > 0 seconds, got {self.normal_every}")
        if self.positive_every < 1:
            problems.append(f"--positive_every must be >= 1, got {self.positive_every}")
        if not 1 <= self.jpeg_quality <= 100:
            problems.append(f"--jpeg_quality must be in 1..100, got {self.jpeg_quality}")
        if self.undistort and not self.camera_info_topic:
            problems.append("--undistort true needs --camera_info_topic")
        if self.workers < 1:
            problems.append(f"--workers must be >= 1, got {self.workers}")
        if problems:
            raise BagError("; ".join(problems))


@dataclass
class ProposeConfig:
    """Candidate events from a topic, for a person to verify (``--propose_from``).

    Args:
        propose_from: topic to propose events from: sensor_msgs/Joy or geometry_msgs/Twist(Stamped) (a person
            driving: each start of activity after a quiet time) or a std_msgs mode topic (each change of value).
        propose_quiet: seconds without activity before new activity is a new candidate.
        propose_deadzone: joystick axes and velocities at or below this are no activity.
        propose_value: on a mode topic, propose only changes into this value (e.g. manual or true).
    """

    propose_from: str | None = None
    propose_quiet: float = 5.0
    propose_deadzone: float = 0.05
    propose_value: str | None = None


@dataclass
class Row:
    path: str
    label: int
    scenario: str
    sequence: str
    frame_id: str
    stamp_ns: int
    topic_index: int


@dataclass
class HazardSetResult:
    root: Path
    positives: int
    normals: int
    written: int
    existing: int
    events: list[dict]  # line, bag, scenario, sequence, frames
    bags: list[dict]  # name, images, positives, normals
    failed: dict = field(default_factory=dict)
    failures: list[str] = field(default_factory=list)
    seconds: float = 0.0


def _rgb_format(config: HazardSetConfig, scan: BagScan) -> str:
    if config.rgb_format != "auto":
        return config.rgb_format
    return "copy" if scan.streams[config.rgb_topic].kind == "jpeg" and not config.undistort else "png"


def _select(scan: BagScan, source: BagSource, events: list, config: HazardSetConfig, events_path: Path,
            suffix: str) -> tuple[list[Row], list[dict]]:
    stream = scan.streams[config.rgb_topic]
    keep = first_of_each_stamp(stream.stamp)
    t, index = stream.stamp[keep], stream.index[keep]
    window, margin = int(round(config.window * NS)), int(round(config.margin * NS))
    rows, described = [], []

    def row(p: int, label: int, scenario: str, sequence: str) -> Row:
        frame_id = f"{source.name}_{int(index[p]):06d}"
        return Row(f"{IMAGES_DIR}/{source.name}/{frame_id}{suffix}", label, scenario, sequence, frame_id, int(t[p]),
                   int(index[p]))

    mine = sorted((e for e in events if e.bag == source.name), key=lambda e: e.time_ns)
    for n, event in enumerate(mine, 1):
        members = window_members(t, event.time_ns, window, margin)[:: config.positive_every]
        if members.size == 0:
            span = f"{stamp_text(int(t.min()))} to {stamp_text(int(t.max()))} s" if t.size else "none"
            start, end = stamp_text(event.time_ns - window), stamp_text(event.time_ns - margin)
            raise EventsError(f"{events_path}:{event.line}: no image of {config.rgb_topic} in bag {source.name} "
                              f"between {start} and {end} s (time - window to time - margin); the bag's images span "
                              f"{span}. Is the time on the clock of the image stamps (see --stamp)?")
        sequence = f"{source.name}_{event.scenario}_{n:02d}"
        rows += [row(int(p), 1, event.scenario, sequence) for p in members]
        described.append({"line": event.line, "bag": source.name, "time": stamp_text(event.time_ns),
                          "scenario": event.scenario, "sequence": sequence, "frames": int(members.size)})
    normals, stretches = normal_members(t, [e.time_ns for e in mine], int(round(config.gap * NS)),
                                        int(round(config.normal_every * NS)))
    rows += [row(int(p), 0, "", f"{source.name}_normal_{int(s):02d}") for p, s in zip(normals, stretches)]
    return rows, described


def _prepare(root: Path, config: HazardSetConfig) -> None:
    path = root / RECORD
    if not path.is_file():
        return
    try:
        old = json.loads(path.read_text())["image_settings"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise BagError(f"{path}: not a readable hazard-set record ({exc}); remove it or use another --out") from exc
    new = config.image_settings()
    changed = [f"{k} {old.get(k)!r} → {new.get(k)!r}" for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)]
    if not changed:
        return
    if not config.overwrite:
        raise BagError(f"{path}: the set was written with other image settings ({'; '.join(changed)}); pass "
                       "--overwrite true to rebuild it (its images are removed first), or use another --out")
    shutil.rmtree(root / IMAGES_DIR, ignore_errors=True)
    path.unlink()


def build_hazard_set(bags: Sequence[str | Path], events_path: str | Path, out: str | Path, config: HazardSetConfig,
                     progress: bool = False) -> HazardSetResult:
    """Write the Stage 2 hazard set of ``bags`` and the verified events at ``events_path`` into ``out``.

    Raises :class:`BagError` (an :class:`~gaft.data.bags.events.EventsError` for events.csv, naming the line)
    before any image is written when a bag, topic, event or setting cannot be used.
    """
    from gaft.data.hazard import HazardManifest, ManifestError

    start = time.perf_counter()
    config.check()
    events_path = Path(events_path)
    events = read_events(events_path)
    sources = [resolve_bag(b) for b in bags]
    if not sources:
        raise BagError("no bag given (--bags)")
    unique_names(sources)
    check_events(events, [s.name for s in sources], int(round(config.window * NS)), int(round(config.margin * NS)),
                 events_path)
    root = Path(out)
    root.mkdir(parents=True, exist_ok=True)
    _prepare(root, config)

    plans = []  # (source, scan, rows, rgb format, undistort camera)
    described, per_bag = [], []
    for source in sources:
        with open_bag(source) as reader:
            info = TopicRequest(config.camera_info_topic, "camera_info", "--camera_info_topic") \
                if config.undistort else None
            scan = scan_bag(reader, source, TopicRequest(config.rgb_topic, COLOUR, "--rgb_topic"), None, info,
                            config.stamp)
        camera = None
        if config.undistort:
            output_camera(scan, config.rgb_topic, None, undistort=True, ignore_distortion=False)
            camera = scan.camera if scan.camera.distorted else None
        fmt = _rgb_format(config, scan)
        rows, about = _select(scan, source, events, config, events_path, ".jpg" if fmt in ("jpeg", "copy") else ".png")
        plans.append((source, scan, rows, fmt, camera))
        described += about
        per_bag.append({"name": source.name, "images": len(scan.streams[config.rgb_topic]),
                        "positives": sum(r.label for r in rows), "normals": sum(1 - r.label for r in rows)})
    if not any(b["normals"] for b in per_bag):
        raise BagError(f"no normal frames: every image is within --gap {config.gap} s of an event; lower --gap (at "
                       f"least --window {config.window} s) or add bags without events")

    result = HazardSetResult(root, 0, 0, 0, 0, described, per_bag)
    done_rows: list[Row] = []
    with frame_pool(config.workers) as pool, ProgressBar(progress) as bar:
        for source, scan, rows, fmt, camera in plans:
            todo = [r for r in rows if not (root / r.path).is_file()]
            result.existing += len(rows) - len(todo)
            size = scan.streams[config.rgb_topic].size
            with open_bag(source) as reader:
                wanted = {config.rgb_topic: {r.topic_index: r for r in todo}}
                jobs = (FrameJob(r.frame_id, where(source, config.rgb_topic, r.topic_index, r.stamp_ns), image,
                                 str(root / r.path), fmt, size, jpeg_quality=config.jpeg_quality, camera=camera)
                        for r, _, image in selected_images(reader, scan, wanted))
                for outcome in bar.track(run_jobs(jobs, pool, 4 * config.workers), source.name, len(todo)):
                    if outcome.ok:
                        result.written += 1
                    else:
                        result.failed[outcome.reason] = result.failed.get(outcome.reason, 0) + 1
                        if len(result.failures) < 50:
                            result.failures.append(outcome.message)
            done_rows += [r for r in rows if (root / r.path).is_file()]
    result.positives = sum(r.label for r in done_rows)
    result.normals = len(done_rows) - result.positives
    _write_manifest(root / MANIFEST, done_rows)
    settings = {k: v for k, v in asdict(config).items() if k not in ("workers", "overwrite")}
    write_json(root / RECORD, {"format": RECORD_FORMAT, "image_settings": config.image_settings(), "settings": settings,
                               "events_file": str(events_path), "bags": [str(s.path) for s in sources],
                               "events": described, "per_bag": per_bag, "failed": result.failed,
                               "failures": result.failures})
    try:
        HazardManifest.load(root)
    except ManifestError as exc:
        raise BagError(f"the hazard set written to {root} does not validate: {exc}") from exc
    result.seconds = time.perf_counter() - start
    return result


def _write_manifest(path: Path, rows: list[Row]) -> None:
    buffer = io.StringIO()
    out = csv.writer(buffer, lineterminator="\n")
    out.writerow(["path", "label", "scenario", "sequence", "frame_id", "timestamp"])
    for r in sorted(rows, key=lambda r: (r.frame_id.rsplit("_", 1)[0], r.stamp_ns, r.frame_id)):
        out.writerow([r.path, r.label, r.scenario, r.sequence, r.frame_id, stamp_text(r.stamp_ns)])
    atomic_write(path, buffer.getvalue())


# proposals ---------------------------------------------------------------------------------------------------


def propose_events(bags: Sequence[str | Path], config: ProposeConfig, stamp: str = "header") -> list[Candidate]:
    """Candidate events of ``bags`` from ``config.propose_from`` (see :class:`ProposeConfig`), to verify by hand."""
    topic = config.propose_from
    if not topic:
        raise BagError("--propose_from needs a topic")
    sources = [resolve_bag(b) for b in bags]
    unique_names(sources)
    quiet = int(round(config.propose_quiet * NS))
    candidates = []
    for source in sources:
        with open_bag(source) as reader:
            connections = topic_connections(reader, source, topic, PROPOSAL_TYPES, "--propose_from")
            times, values, msgtype = [], [], connections[0].msgtype
            for message in walk(reader, source, connections):
                msg = deserialize(reader, source, message)
                t = header_ns(msg) if stamp == "header" else None
                times.append(t if t else message.bag_ns)  # Twist, Bool, String have no header
                values.append(proposal_value(msg, message.msgtype, config.propose_deadzone))
        t = np.asarray(times, dtype=np.int64)
        if msgtype in ACTIVITY_TYPES:
            for i in activity_onsets(t, np.asarray(values, dtype=bool), quiet):
                candidates.append(Candidate(source.name, int(t[i]), f"{topic}: activity starts after at least "
                                                                    f"{config.propose_quiet:g} s without"))
        else:
            for i in value_changes(values, config.propose_value):
                candidates.append(Candidate(source.name, int(t[i]), f"{topic}: {values[i - 1]} -> {values[i]}"))
    return candidates
