"""Where ``gaft detect`` reads frames: an image folder, a video file, a gaft manifest, a camera or a robot log.

:func:`open_source` picks the reader from the input: an integer is a camera index; with a ``topic`` the
input is a ROS 1 or ROS 2 bag (:mod:`gaft.deploy.bag_source`); a folder with a ``manifest.csv`` or a
``.csv`` file is a gaft manifest; any other folder is an image folder; any other file is a video. Every
reader yields :class:`Frame` records in input order; a frame that cannot be read is still yielded, with
``rgb=None`` and the reason in ``error``, so the caller counts and skips it and the run goes on.

- **Image folder**: the image files directly in the folder (``.png .jpg .jpeg .bmp .tif .tiff .webp``),
  in natural order (``f2.png`` before ``f10.png``); no timestamps.
- **Video** (OpenCV ``VideoCapture``): frames in order; ``timestamp`` from ``CAP_PROP_POS_MSEC`` (seconds
  from the start), or frame index / fps where the container gives no positions. A failed read before the
  frame count the container announces is reported as an unreadable frame; reading stops after
  :data:`MAX_CONSECUTIVE_FAILURES` failures in a row (a truncated file).
- **Manifest** (gaft's ``manifest.csv``, docs/method.md §2): a hazard set (``path,label,scenario
  [,sequence][,frame_id][,timestamp]``) or an RGB-D traversal set (``rgb,depth[,sequence][,timestamp]``),
  paths relative to the manifest's folder. ``sequence``, ``timestamp`` (seconds), ``label`` and
  ``frame_id`` are read where present; rows in file order. The file is read by the training side's
  reader (:func:`gaft.data.manifest.read_manifest`), so a line of another width, a line that is not UTF-8
  (a Latin-1 export), a timestamp that is not a finite number or a label other than 0/1 is refused before
  any frame is read, each problem with its line. A missing or unreadable image is an unreadable
  frame, not an error. A path that leaves the manifest's folder (absolute, ``..``, a symlink out) is
  refused before any frame is read unless ``allow_outside_root`` (the rule of the training manifests,
  :mod:`gaft.data.root`).
- **Camera** (``VideoCapture(index)``): frames until ``max_frames`` or Ctrl-C; ``timestamp`` is the wall
  clock (seconds since the epoch) when the frame arrived.

Image files are judged before they are decoded (:func:`gaft.data.image_header.peek_header`): a PNG or
JPEG without its end marker (truncated: OpenCV would decode the part that is there and only warn
"Premature end of JPEG file") or with a header over the pixel limit is an unreadable frame.
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import cv2
import numpy as np

from gaft.data.image_header import MAX_PIXELS, ImageHeader, ImageHeaderError, check_header, peek_header
from gaft.data.manifest import ManifestFileError, read_manifest, timestamp_problem
from gaft.data.root import RootGuard
from gaft.deploy.frames import Frame, FrameSource
from gaft.errors import UserError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
MANIFEST_NAME = "manifest.csv"
# the columns detect reads (any others are ignored); a manifest needs "path" or "rgb"
MANIFEST_COLUMNS = ("path", "rgb", "depth", "label", "scenario", "sequence", "frame_id", "timestamp")
MANIFEST_FORM = "path,label,scenario[,sequence][,frame_id][,timestamp] or rgb,depth[,sequence][,timestamp]"
MAX_CONSECUTIVE_FAILURES = 16
SOURCE_KINDS = ("folder", "video", "manifest", "camera", "bag")
__all__ = ["Frame", "FrameSource", "SourceError", "open_source", "read_image"]  # Frame: gaft.deploy.frames


class SourceError(UserError, ValueError):
    """The input cannot be opened as any source (the message names it and what was expected)."""


def natural_key(name: str) -> list:
    """Sort key that orders digit runs by value: ``f2.png`` < ``f10.png``."""
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", name)]


def read_image(path: Path, max_pixels: int | None = MAX_PIXELS) -> tuple[np.ndarray | None, str | None]:
    """RGB uint8 [H, W, 3] of an image file, or None and why it cannot be a frame (never raises)."""
    if not path.is_file():
        return None, f"file not found: {path}"
    try:
        peek_header(path, max_pixels)  # truncated, empty or oversized PNG/JPEG: refused before decoding
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    except ImageHeaderError as err:
        return None, f"cannot decode {path}: {err}"
    except OSError as err:
        return None, f"cannot read {path}: {err.strerror or err}"
    except cv2.error as err:  # a few codecs raise instead of returning None
        return None, f"cannot decode {path}: {err}"
    if bgr is None:
        return None, f"cannot decode {path} as an image"
    try:  # formats without a header check (BMP, TIFF, WebP): the limit on what was decoded
        check_header(ImageHeader("other", bgr.shape[1], bgr.shape[0], 3), max_pixels)
    except ImageHeaderError as err:
        return None, f"cannot decode {path}: {err}"
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), None


class ImageFolder(FrameSource):
    kind = "folder"

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        files = [p for p in self.folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES]
        if not files:
            raise SourceError(f"{self.folder}: no image files ({', '.join(IMAGE_SUFFIXES)}) in the folder")
        self.files = sorted(files, key=lambda p: natural_key(p.name))
        self.total = len(self.files)

    def describe(self) -> str:
        return f"image folder {self.folder} ({self.total} images)"

    def readers(self) -> Iterator[Callable[[], Frame]]:
        for i, path in enumerate(self.files):
            yield partial(self._frame, i, path)

    @staticmethod
    def _frame(i: int, path: Path) -> Frame:
        rgb, error = read_image(path)
        return Frame(index=i, name=path.name, rgb=rgb, error=error)

    def __iter__(self) -> Iterator[Frame]:
        return (read() for read in self.readers())


class _Capture(FrameSource):
    """Frames of an OpenCV ``VideoCapture``."""

    def __init__(self, capture: cv2.VideoCapture, what: str) -> None:
        if not capture.isOpened():
            raise SourceError(f"{what}: OpenCV cannot open it")
        self.capture = capture
        fps = capture.get(cv2.CAP_PROP_FPS)
        self.fps = float(fps) if fps and math.isfinite(fps) and fps > 0 else None

    def close(self) -> None:
        if self.capture is not None:
            self.capture.release()
            self.capture = None


class VideoFile(_Capture):
    kind = "video"

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        super().__init__(cv2.VideoCapture(str(self.path)), f"video {self.path}")
        count = int(self.capture.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        self.total = count if count > 0 else None

    def describe(self) -> str:
        rate = f", {self.fps:g} fps" if self.fps else ""
        count = f"{self.total} frames" if self.total else "frame count unknown"
        return f"video {self.path} ({count}{rate})"

    def __iter__(self) -> Iterator[Frame]:
        i, failures = 0, 0
        while self.capture is not None:
            ok, bgr = self.capture.read()
            if not ok or bgr is None:
                failures += 1
                # past the announced end, or too many failures in a row: the stream is over
                if self.total is None or i >= self.total or failures >= MAX_CONSECUTIVE_FAILURES:
                    break
                yield Frame(index=i, name=f"frame {i}", rgb=None, error=f"cannot decode frame {i} of {self.path}")
                i += 1
                continue
            failures = 0
            msec = self.capture.get(cv2.CAP_PROP_POS_MSEC)
            if msec is not None and math.isfinite(msec) and (msec > 0 or i == 0):
                stamp = float(msec) / 1000.0
            else:
                stamp = i / self.fps if self.fps else None
            yield Frame(index=i, name=f"frame {i}", rgb=cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), timestamp=stamp)
            i += 1
        self.close()


class Camera(_Capture):
    kind = "camera"

    def __init__(self, index: int, max_frames: int | None = None) -> None:
        self.index = int(index)
        super().__init__(cv2.VideoCapture(self.index), f"camera {self.index}")
        self.total = max_frames

    def describe(self) -> str:
        return f"camera {self.index}" + (f" ({self.total} frames)" if self.total else " (until Ctrl-C)")

    def __iter__(self) -> Iterator[Frame]:
        i, failures = 0, 0
        while self.capture is not None and (self.total is None or i < self.total):
            ok, bgr = self.capture.read()
            stamp = time.time()
            if not ok or bgr is None:
                failures += 1
                if failures >= MAX_CONSECUTIVE_FAILURES:
                    break
                yield Frame(index=i, name=f"frame {i}", rgb=None, timestamp=stamp,
                            error=f"camera {self.index} delivered no frame")
                i += 1
                continue
            failures = 0
            yield Frame(index=i, name=f"frame {i}", rgb=cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), timestamp=stamp)
            i += 1
        self.close()


@dataclass(frozen=True)
class ManifestEntry:
    path: str
    line: int
    sequence: str = ""
    timestamp: float | None = None
    label: int | None = None
    scenario: str = ""
    frame_id: str = ""


class Manifest(FrameSource):
    """A gaft manifest (hazard or traversal set); see the module docstring."""

    kind = "manifest"

    def __init__(self, path: str | Path, allow_outside_root: bool = False) -> None:
        path = Path(path)
        self.file = path / MANIFEST_NAME if path.is_dir() else path
        self.root = self.file.parent
        self.entries = self._read(self.file)
        if not allow_outside_root:
            self._confine()
        self.total = len(self.entries)
        self.has_labels = all(e.label is not None for e in self.entries)
        self.has_sequences = any(e.sequence for e in self.entries)
        self.has_timestamps = any(e.timestamp is not None for e in self.entries)

    @staticmethod
    def _read(file: Path) -> list[ManifestEntry]:
        """The rows of ``file``, read by the training side's manifest reader (:mod:`gaft.data.manifest`).

        That reader locates every problem (a line of another width, a line that is not UTF-8); the
        checks here are detect's own (an image column, numeric timestamps, 0/1 labels). All problems are
        reported at once, each as ``file:line: reason``.
        """
        try:
            manifest = read_manifest(file, (), MANIFEST_COLUMNS, form=MANIFEST_FORM)
        except ManifestFileError as err:
            raise SourceError(str(err)) from err
        problems = [f"{file}:{line}: {message}" if line else f"{file}: {message}"
                    for line, message in manifest.problems]
        column = "path" if "path" in manifest.columns else "rgb" if "rgb" in manifest.columns else None
        if manifest.header_ok and column is None:
            raise SourceError(f"{file}:1: a gaft manifest names its images in a 'path' (hazard set) or 'rgb' "
                              f"(traversal set) column; header is {','.join(manifest.columns) or 'empty'}")
        entries = []
        for row in manifest.lines:
            line, get = row.line, row.get
            stamp_problem = timestamp_problem(get("timestamp"))
            if stamp_problem:
                problems.append(f"{file}:{line}: {stamp_problem}")
            label = None
            if "label" in manifest.columns:
                if get("label") not in ("0", "1"):
                    problems.append(f"{file}:{line}: label must be 0 or 1, got {get('label')!r}")
                else:
                    label = int(get("label"))
            stamp = float(get("timestamp")) if get("timestamp") and not stamp_problem else None
            entries.append(ManifestEntry(path=get(column), line=line, sequence=get("sequence"), timestamp=stamp,
                                         label=label, scenario=get("scenario"),
                                         frame_id=get("frame_id") or get(column)))
        if len(problems) == 1:
            raise SourceError(problems[0])
        if problems:
            listing = "\n".join(f"  {p}" for p in problems)
            raise SourceError(f"{len(problems)} problem(s) in {file}:\n{listing}")
        if not entries:
            raise SourceError(f"{file}: no rows")
        return entries

    def _confine(self) -> None:
        """Refuse rows whose image lies outside the manifest's folder (one line: the first, and how many)."""
        guard = RootGuard(self.root)
        bad = [(e, problem) for e in self.entries if (problem := guard.problem(e.path)) is not None]
        if bad:
            (entry, problem), more = bad[0], len(bad) - 1
            raise SourceError(f"{self.file}:{entry.line}: path {entry.path!r} leaves the manifest's folder: {problem}"
                              + (f" (and {more} more row{'s' * (more > 1)})" if more else "")
                              + "; keep the images below it, or pass --allow_outside_root true for a shared store")

    def describe(self) -> str:
        kind = "hazard set" if self.has_labels else "manifest"
        return f"{kind} {self.file} ({self.total} frames)"

    def readers(self) -> Iterator[Callable[[], Frame]]:
        for i, e in enumerate(self.entries):
            yield partial(self._frame, i, e)

    def _frame(self, i: int, e: ManifestEntry) -> Frame:
        rgb, error = read_image(self.root / e.path)
        if error is not None:
            error = f"{self.file}:{e.line}: {error}"
        return Frame(index=i, name=e.frame_id, rgb=rgb, timestamp=e.timestamp, sequence=e.sequence,
                     label=e.label, scenario=e.scenario, error=error)

    def __iter__(self) -> Iterator[Frame]:
        return (read() for read in self.readers())


def open_source(spec: str | int | Path, max_frames: int | None = None, allow_outside_root: bool = False,
                topic: str | None = None) -> FrameSource:
    """The reader for ``spec`` (see the module docstring for how the kind is chosen).

    Args:
        spec: camera index, image folder, video file, manifest (file or folder), or a bag (with ``topic``).
        max_frames: a camera's frame count.
        allow_outside_root: a manifest may name images outside its folder.
        topic: the image topic of a bag (``sensor_msgs/Image`` or ``CompressedImage``).
    """
    text = str(spec).strip()
    if topic:
        from gaft.deploy.bag_source import BagFrames

        return BagFrames(text, topic)
    if isinstance(spec, int) or re.fullmatch(r"\d+", text):
        return Camera(int(text), max_frames=max_frames)
    path = Path(text)
    if not path.exists():
        raise SourceError(f"{path}: no such file or folder (expected an image folder, a video file, a "
                          "manifest.csv, a bag with --topic, or a camera index)")
    if path.suffix.lower() == ".bag" or (path / "metadata.yaml").is_file():
        raise SourceError(f"{path}: a ROS bag; name its image topic with --topic (e.g. /camera/color/image_raw)")
    if path.is_dir():
        return Manifest(path, allow_outside_root) if (path / MANIFEST_NAME).is_file() else ImageFolder(path)
    if path.suffix.lower() == ".csv":
        return Manifest(path, allow_outside_root)
    if path.suffix.lower() in IMAGE_SUFFIXES:
        raise SourceError(f"{path}: a single image; pass the folder that holds it")
    return VideoFile(path)
