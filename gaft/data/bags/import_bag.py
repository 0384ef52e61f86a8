"""ROS bags → the Stage 1 RGB-D traversal layout (``gaft data import-bag``).

::

    ROOT/manifest.csv            rgb,depth,sequence,timestamp[,camera]   one row per frame, sequence = bag name
    ROOT/camera.json             K, width, height, depth_scale 0.001, depth_max (cameras/<bag>.json when bags differ)
    ROOT/rgb/<bag>/<frame>.png   colour (PNG, or the recorded JPEG as it is with rgb_format auto)
    ROOT/depth/<bag>/<frame>.png 16-bit millimetres, 0 invalid
    ROOT/import/<bag>.json       the bag's import record: settings, counts, camera, frames

A frame is a colour image and the depth image nearest in time (mutual nearest within
``sync_tolerance``), subsampled by ``every`` and ``max_hz``; its id is ``<bag>_<colour message index>``
and its ``timestamp`` the colour image's time in seconds (nine decimals, exact). Each bag is scanned
once (times, encodings, sizes, the camera: every check happens before any file is written), then its
selected frames are decoded and written by ``workers`` processes, each file atomically.

Resumable: a frame whose depth file exists is not written again, a bag whose record says ``done`` with
the same settings is not read again, and the manifest lists every bag imported into ROOT so far (bags
can be added one run at a time). A bag imported before with other settings is refused unless
``overwrite``, which removes its frames first.
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from gaft.data.bags.errors import BagError, where
from gaft.data.bags.layout import DONE, RECORD_FORMAT, RUNNING, read_record, record_path, write_layout
from gaft.data.bags.reader import BagSource, open_bag, resolve_bag, unique_names
from gaft.data.bags.scan import COLOUR, DEPTH, BagScan, TopicRequest, output_camera, scan_bag, selected_images
from gaft.data.bags.sync import NS, first_of_each_stamp, pair_nearest, subsample
from gaft.data.bags.writer import FrameJob, FrameResult, ProgressBar, frame_pool, run_jobs
from gaft.io import write_json
from gaft.records import differences

RGB_DIR, DEPTH_DIR = "rgb", "depth"


@dataclass
class BagImportConfig:
    """Settings of ``gaft data import-bag``: which topics, how frames are paired, subsampled and written.

    Args:
        rgb_topic: colour images: sensor_msgs/Image (rgb8, bgr8, rgba8, bgra8, mono8) or a JPEG/PNG CompressedImage.
        depth_topic: depth registered to the colour camera: Image 16UC1/mono16 (mm) or 32FC1 (m), or compressedDepth.
        camera_info_topic: CameraInfo of the colour camera (K, width, height and distortion are read from it).
        sync_tolerance: largest time difference in seconds between the colour and depth image of one frame.
        every: keep every N-th frame.
        max_hz: keep at most this many frames per second (after every); null keeps all.
        stamp: a message's time: its header stamp (when the sensor took it) or when the bag recorded it.
        rgb_format: colour files: png (lossless), jpeg, or auto (JPEG messages copied as they are, else PNG).
        jpeg_quality: JPEG quality (1-100) when colour is encoded as JPEG.
        undistort: undistort colour and depth with OpenCV when the camera has distortion (camera.json holds the new K).
        ignore_distortion: import images of a camera with distortion as they are (the prior treats them as pinhole).
        depth_max: depth_max of camera.json in metres (depth at or beyond it is invalid); null for none.
        workers: processes that decode and write frames (1: this process).
        overwrite: re-import a bag that was imported into ROOT with other settings (its old frames are removed).
    """

    rgb_topic: str
    depth_topic: str
    camera_info_topic: str
    sync_tolerance: float = 0.02
    every: int = 1
    max_hz: float | None = None
    stamp: Literal["header", "bag"] = "header"
    rgb_format: Literal["auto", "png", "jpeg"] = "auto"
    jpeg_quality: int = 95
    undistort: bool = False
    ignore_distortion: bool = False
    depth_max: float | None = None
    workers: int = 1
    overwrite: bool = False

    def settings(self) -> dict:
        """The values that decide the imported frames (not how many workers write them)."""
        return {k: v for k, v in asdict(self).items() if k not in ("workers", "overwrite")}

    def check(self) -> None:
        """Raise :class:`BagError` for settings that cannot work, naming the option."""
        problems = []
        if not self.sync_tolerance >= 0:
            problems.append(f"--sync_tolerance must be >= 0 seconds, got {self.sync_tolerance}")
        if self.every < 1:
            problems.append(f"--every must be >= 1, got {self.every}")
        if self.max_hz is not None and not self.max_hz > 0:
            problems.append(f"--max_hz must be > 0 (or null), got {self.max_hz}")
        if not 1 <= self.jpeg_quality <= 100:
            problems.append(f"--jpeg_quality must be in 1..100, got {self.jpeg_quality}")
        if self.undistort and self.ignore_distortion:
            problems.append("--undistort and --ignore_distortion exclude each other")
        if self.depth_max is not None and not self.depth_max > 0:
            problems.append(f"--depth_max must be > 0 metres (or null), got {self.depth_max}")
        if self.workers < 1:
            problems.append(f"--workers must be >= 1, got {self.workers}")
        if problems:
            raise BagError("; ".join(problems))


@dataclass(frozen=True)
class Frame:
    """One planned frame of a bag."""

    frame_id: str
    stamp_ns: int  # the colour image's time
    rgb_index: int  # message index in the colour topic
    depth_index: int
    offset_ns: int  # depth time - colour time
    rgb: str  # paths relative to ROOT
    depth: str


@dataclass
class BagPlan:
    """What a bag's scan decided: its frames, the camera they are written with, and the counts."""

    source: BagSource
    scan: BagScan
    frames: list[Frame]
    camera: dict  # camera.json content
    recorded_camera: dict
    rgb_format: str  # "png", "jpeg" or "copy"
    counts: dict
    notes: list[str] = field(default_factory=list)


@dataclass
class BagSummary:
    """The outcome of one bag: counts from the scan, frames written now, already there, or failed."""

    name: str
    path: str
    status: str  # "imported", "already imported"
    counts: dict
    written: int = 0
    existing: int = 0
    failed: dict = field(default_factory=dict)  # reason -> count
    failures: list[str] = field(default_factory=list)  # the first messages
    notes: list[str] = field(default_factory=list)
    camera: str = ""
    seconds: float = 0.0


@dataclass
class ImportResult:
    root: Path
    bags: list[BagSummary]
    frames: int  # rows of the manifest (every bag imported into ROOT)
    sequences: int
    camera_files: list[str]
    seconds: float

    @property
    def written(self) -> int:
        return sum(b.written for b in self.bags)


# planning ----------------------------------------------------------------------------------------------


def _rgb_format(config: BagImportConfig, scan: BagScan) -> str:
    kind = scan.streams[config.rgb_topic].kind
    if config.rgb_format != "auto":
        return config.rgb_format
    return "copy" if kind == "jpeg" and not config.undistort else "png"


def plan_bag(reader: object, source: BagSource, config: BagImportConfig) -> BagPlan:
    """Scan a bag and decide its frames (raises :class:`BagError` before anything is written)."""
    scan = scan_bag(reader, source, TopicRequest(config.rgb_topic, COLOUR, "--rgb_topic"),
                    TopicRequest(config.depth_topic, DEPTH, "--depth_topic"),
                    TopicRequest(config.camera_info_topic, "camera_info", "--camera_info_topic"), config.stamp)
    camera, notes = output_camera(scan, config.rgb_topic, config.depth_topic, config.undistort,
                                  config.ignore_distortion)
    recorded = scan.camera
    colour, depth = scan.streams[config.rgb_topic], scan.streams[config.depth_topic]
    keep_c, keep_d = first_of_each_stamp(colour.stamp), first_of_each_stamp(depth.stamp)
    ic, id_ = pair_nearest(colour.stamp[keep_c], depth.stamp[keep_d], int(round(config.sync_tolerance * NS)))
    pc, pd = keep_c[ic], keep_d[id_]  # positions in the streams, by ascending colour time
    kept = subsample(colour.stamp[pc], config.every, config.max_hz)
    rgb_format = _rgb_format(config, scan)
    suffix = ".jpg" if rgb_format in ("jpeg", "copy") else ".png"
    frames = []
    for k in kept:
        c, d = int(pc[k]), int(pd[k])
        frame_id = f"{source.name}_{int(colour.index[c]):06d}"
        frames.append(Frame(frame_id, int(colour.stamp[c]), int(colour.index[c]), int(depth.index[d]),
                            int(depth.stamp[d] - colour.stamp[c]),
                            f"{RGB_DIR}/{source.name}/{frame_id}{suffix}", f"{DEPTH_DIR}/{source.name}/{frame_id}.png"))
    offsets = np.abs(depth.stamp[pd] - colour.stamp[pc])
    counts = {
        "rgb_messages": len(colour),
        "depth_messages": len(depth),
        "camera_info_messages": scan.camera_info_messages,
        "duplicate_rgb_stamps": len(colour) - int(keep_c.size),
        "duplicate_depth_stamps": len(depth) - int(keep_d.size),
        "paired": int(pc.size),
        "unpaired_rgb": int(keep_c.size - pc.size),
        "unpaired_depth": int(keep_d.size - pd.size),
        "subsampled_out": int(pc.size - kept.size),
        "frames": len(frames),
        "max_pair_offset_ms": round(float(offsets.max()) / 1e6, 3) if offsets.size else None,
    }
    if not frames:
        raise BagError(f"bag {source}: no colour image on {config.rgb_topic} has a depth image on {config.depth_topic} "
                       f"within --sync_tolerance {config.sync_tolerance} s ({len(colour)} colour, {len(depth)} depth "
                       "messages); check the topics, --stamp, or raise the tolerance")
    recorded_json = {"K": list(recorded.K), "D": list(recorded.D), "distortion_model": recorded.distortion_model,
                     "width": recorded.width, "height": recorded.height, "frame_id": recorded.frame_id}
    return BagPlan(source, scan, frames, camera.as_json(depth_max=config.depth_max), recorded_json, rgb_format,
                   counts, notes)


# records -----------------------------------------------------------------------------------------------


def _prepare(root: Path, source: BagSource, config: BagImportConfig) -> dict | None:
    """The bag's existing record when it can be resumed or skipped; None when it starts afresh.

    Refuses a record of another bag with the same name, or of other settings unless ``overwrite``.
    """
    path = record_path(root, source.name)
    record = read_record(path)
    if record is None:
        return None
    other_bag = Path(record["bag"]).resolve() != source.path.resolve()
    changed = differences(record["settings"], config.settings(), "{key} {recorded} → {requested}")
    if not other_bag and not changed:
        return record
    if not config.overwrite:
        if other_bag:
            raise BagError(f"{path}: ROOT already holds a bag named {source.name!r}, imported from {record['bag']}; "
                           f"pass --overwrite true to replace it by {source}, or import into another --out")
        raise BagError(f"{path}: bag {source.name!r} was imported with other settings ({'; '.join(changed)}); pass "
                       "--overwrite true to re-import it (its frames are removed first), or use another --out")
    for folder in (root / RGB_DIR / source.name, root / DEPTH_DIR / source.name):
        shutil.rmtree(folder, ignore_errors=True)
    path.unlink()
    return None


def _record(plan: BagPlan, config: BagImportConfig, status: str, frames: list[Frame], summary: BagSummary) -> dict:
    return {
        "format": RECORD_FORMAT,
        "bag": str(plan.source.path),
        "name": plan.source.name,
        "status": status,
        "settings": config.settings(),
        "camera": plan.camera,
        "recorded_camera": plan.recorded_camera,
        "counts": plan.counts,
        "notes": plan.notes,
        "failed": summary.failed,
        "failures": summary.failures[:50],
        "frames": [[f.frame_id, f.stamp_ns, f.rgb, f.depth] for f in frames],
    }


# writing -----------------------------------------------------------------------------------------------


def _jobs(reader: object, root: Path, plan: BagPlan, config: BagImportConfig, todo: list[Frame]) -> Iterator[FrameJob]:
    by_topic = {config.rgb_topic: {f.rgb_index: f for f in todo}, config.depth_topic: {f.depth_index: f for f in todo}}
    size = plan.scan.streams[config.rgb_topic].size
    camera = None
    if config.undistort and plan.scan.camera.distorted:
        camera = plan.scan.camera
    waiting: dict[str, dict] = {}
    for frame, topic, image in selected_images(reader, plan.scan, by_topic):
        slot = waiting.setdefault(frame.frame_id, {})
        slot[COLOUR if topic == config.rgb_topic else DEPTH] = image
        if len(slot) < 2:
            continue
        del waiting[frame.frame_id]
        at = (f"{where(plan.source, config.rgb_topic, frame.rgb_index, frame.stamp_ns)} with "
              f"{config.depth_topic} message {frame.depth_index}")
        yield FrameJob(frame.frame_id, at, slot[COLOUR], str(root / frame.rgb), plan.rgb_format, size,
                       slot[DEPTH], str(root / frame.depth), config.jpeg_quality, camera)


def import_bag(source: BagSource, root: Path, config: BagImportConfig, pool: object = None,
               bar: ProgressBar | None = None) -> BagSummary:
    """Import one bag into ``root`` (scan, checks, frames, record); the manifest is written by :func:`import_bags`."""
    start = time.perf_counter()
    record = _prepare(root, source, config)
    if record is not None and record["status"] == DONE:
        return BagSummary(source.name, str(source.path), "already imported", record["counts"],
                          existing=len(record["frames"]), notes=record.get("notes", []),
                          camera=_describe(record["camera"]))
    with open_bag(source) as reader:
        plan = plan_bag(reader, source, config)
        summary = BagSummary(source.name, str(source.path), "imported", plan.counts, notes=plan.notes,
                             camera=_describe(plan.camera))
        write_json(record_path(root, source.name), _record(plan, config, RUNNING, [], summary))
        todo = [f for f in plan.frames if not (root / f.depth).is_file()]
        summary.existing = len(plan.frames) - len(todo)
        results = run_jobs(_jobs(reader, root, plan, config, todo), pool, in_flight=4 * max(1, config.workers))
        for result in (bar or ProgressBar(False)).track(results, source.name, len(todo)):
            _count(summary, result)
    done = [f for f in plan.frames if (root / f.depth).is_file()]
    write_json(record_path(root, source.name), _record(plan, config, DONE, done, summary))
    summary.seconds = time.perf_counter() - start
    return summary


def _count(summary: BagSummary, result: FrameResult) -> None:
    if result.ok:
        summary.written += 1
        return
    summary.failed[result.reason] = summary.failed.get(result.reason, 0) + 1
    if len(summary.failures) < 50:
        summary.failures.append(result.message)


def _describe(camera: dict) -> str:
    k = camera["K"]
    return f"{camera['width']}x{camera['height']}, fx={k[0]:g} fy={k[4]:g} cx={k[2]:g} cy={k[5]:g}"


def import_bags(bags: Sequence[str | Path], out: str | Path, config: BagImportConfig,
                progress: bool = False) -> ImportResult:
    """Import ``bags`` into the Stage 1 layout at ``out`` (see the module docstring); returns what happened.

    Every bag is resolved and checked for a unique name before any is read; a bag that fails its checks
    raises :class:`BagError`, and the manifest then lists the bags imported before it (a rerun resumes).
    """
    config.check()
    start = time.perf_counter()
    sources = [resolve_bag(b) for b in bags]
    if not sources:
        raise BagError("no bag given")
    unique_names(sources)
    root = Path(out)
    root.mkdir(parents=True, exist_ok=True)
    summaries = []
    try:
        with frame_pool(config.workers) as pool, ProgressBar(progress) as bar:
            for source in sources:
                summaries.append(import_bag(source, root, config, pool, bar))
    finally:  # the bags done so far are in the manifest even when a later one fails its checks
        frames, sequences, cameras = write_layout(root)
    return ImportResult(root, summaries, frames, sequences, cameras, time.perf_counter() - start)

