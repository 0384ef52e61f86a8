"""RGB-D traversal sets (docs/method.md §2.1): manifest and camera files (one frame's files: frame_files.py).

Layout::

    ROOT/manifest.csv    header rgb,depth[,sequence][,camera][,timestamp]; paths relative to ROOT
    ROOT/camera.json     fx, fy, cx, cy (or row-major 3x3 "K"), width, height, depth_scale[, depth_max]
    ROOT/...             16-bit PNG depth (metres = value * depth_scale) or .npy float32 metres; 8-bit RGB

Every file a manifest names (``rgb``, ``depth``, ``camera``) must lie below ROOT once symlinks are
resolved; an absolute path, a ``..`` that climbs out or a symlink that leaves ROOT is refused with its
line unless the reader is given ``allow_outside_root=True`` (a shared image store).

Invalid depth (0, NaN, ±inf, negative, ≥ depth_max when set) is returned as 0 in a float32 map.
Problems that concern the whole set (manifest, camera files) raise at construction; problems of one
frame (a missing or unreadable file, a size mismatch) raise :class:`FrameError` from :meth:`TraversalSet.frame`,
whose ``reason`` lets a long run count them instead of stopping.
"""

from __future__ import annotations

import json
import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gaft.camera import Camera
from gaft.data.frame_files import DepthEncoding, FrameError, read_depth, read_rgb  # re-exported: the set's readers
from gaft.data.manifest import MIN_FRAME_SIDE, ManifestFileError, read_manifest, timestamp_problem
from gaft.data.root import OUTSIDE_ROOT_HINT, RootGuard
from gaft.errors import UserError
from gaft.io import file_sha256

log = logging.getLogger(__name__)

MANIFEST = "manifest.csv"
DEFAULT_CAMERA = "camera.json"
MANIFEST_COLUMNS = ("rgb", "depth")
OPTIONAL_COLUMNS = ("sequence", "camera", "timestamp")
HEADER_FORM = "rgb,depth[,sequence][,camera][,timestamp]"
RGB_SUFFIXES = (".png", ".jpg", ".jpeg")
DEPTH_SUFFIXES = (".png", ".npy")
CAMERA_KEYS = ("fx", "fy", "cx", "cy", "K", "width", "height", "depth_scale", "depth_max")



class DatasetError(UserError, ValueError):
    """A problem with the set as a whole (manifest or camera file); names the file and line or key."""


# camera ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CameraFile:
    """One camera file: the camera of the full-size images and the depth encoding."""

    camera: Camera
    depth: DepthEncoding
    path: str = ""
    warnings: tuple[str, ...] = ()  # accepted but suspicious: unknown keys, a principal point off the image


def _number(data: dict, key: str, where: str) -> float:
    if key not in data:
        raise DatasetError(f"{where}: missing key {key!r}")
    value = data[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise DatasetError(f"{where}: key {key!r} must be a finite number, got {value!r}")
    return float(value)


def load_camera(path: str | os.PathLike) -> CameraFile:
    """Read and validate a camera file (fx/fy/cx/cy or "K", width, height, depth_scale[, depth_max])."""
    path = Path(path)
    where = str(path)
    if not path.is_file():
        raise DatasetError(f"camera file {where} does not exist")
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DatasetError(f"{where}: not a readable JSON file: {exc}") from exc
    if not isinstance(data, dict):
        raise DatasetError(f"{where}: expected a JSON object with fx, fy, cx, cy (or K), width, height, depth_scale")
    if "K" in data:
        try:
            K = np.asarray(data["K"], dtype=np.float64)
        except (TypeError, ValueError):
            K = np.empty(0)
        if K.size != 9 or not np.isfinite(K).all():
            raise DatasetError(f"{where}: key 'K' must be a row-major 3x3 list of 9 numbers, got {data['K']!r}")
        K = K.reshape(3, 3)
        if K[0, 1] != 0.0:
            raise DatasetError(f"{where}: key 'K' has a skew term K[0][1] = {K[0, 1]}; only skew-free pinholes "
                               "are supported")
        if K[2].tolist() != [0.0, 0.0, 1.0] or K[1, 0] != 0.0:
            raise DatasetError(f"{where}: key 'K' must be the row-major intrinsic matrix [[fx, 0, cx], [0, fy, cy], "
                               f"[0, 0, 1]], got rows {K.tolist()} (transposed, or a projection matrix?)")
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        names = ("K[0][0] (fx)", "K[1][1] (fy)")
        for key, value, cell in (("fx", fx, "K[0][0]"), ("fy", fy, "K[1][1]"), ("cx", cx, "K[0][2]"),
                                 ("cy", cy, "K[1][2]")):
            if key in data and not math.isclose(_number(data, key, where), value, rel_tol=1e-9, abs_tol=1e-9):
                raise DatasetError(f"{where}: key {key!r} = {data[key]} contradicts {cell} = {value} of key 'K'; "
                                   "give either K or fx, fy, cx, cy (or the same values in both)")
    else:
        fx, fy, cx, cy = (_number(data, k, where) for k in ("fx", "fy", "cx", "cy"))
        names = ("fx", "fy")
    for name, value in zip(names, (fx, fy)):
        if not value > 0:
            raise DatasetError(f"{where}: key {name} must be > 0, got {value}")
    width, height = _number(data, "width", where), _number(data, "height", where)
    for name, value in (("width", width), ("height", height)):
        if value <= 0 or value != int(value):
            raise DatasetError(f"{where}: key {name!r} must be a positive integer, got {value}")
    depth_scale = _number(data, "depth_scale", where)
    if depth_scale <= 0:
        raise DatasetError(f"{where}: key 'depth_scale' (metres per stored unit) must be > 0, got {depth_scale}")
    depth_max = data.get("depth_max")
    if depth_max is not None:
        depth_max = _number(data, "depth_max", where)
        if depth_max <= 0:
            raise DatasetError(f"{where}: key 'depth_max' must be > 0 or null, got {depth_max}")
    camera = Camera(float(fx), float(fy), float(cx), float(cy), int(width), int(height))
    warnings = []
    unknown = [key for key in data if key not in CAMERA_KEYS]
    if unknown:
        warnings.append(f"{where}: unknown key(s) {', '.join(map(repr, unknown))} ignored (a camera file holds "
                        f"{', '.join(CAMERA_KEYS)})")
    if not (-0.5 <= cx <= width - 0.5 and -0.5 <= cy <= height - 0.5):
        warnings.append(f"{where}: principal point (cx, cy) = ({cx:g}, {cy:g}) lies outside the {int(width)}x"
                        f"{int(height)} image (intrinsics of another resolution?)")
    return CameraFile(camera, DepthEncoding(depth_scale, depth_max), where, tuple(warnings))


def _listing(problems: list[str], path: Path) -> str:
    """One problem on one line (it names its file and line); several, one per line under a count."""
    if len(problems) == 1:
        return problems[0]
    return f"{len(problems)} problems in {path}:\n  " + "\n  ".join(problems)


# the set --------------------------------------------------------------------------------------


@dataclass
class TraversalFrame:
    rgb: np.ndarray | None  # [H, W, 3] uint8
    depth: np.ndarray  # [H, W] float32 metres, 0 where invalid
    camera: Camera  # of the full-size images
    frame_id: str  # the RGB file's stem
    sequence: str
    rgb_path: Path
    depth_path: Path


_WARNED: set[str] = set()


@dataclass(frozen=True)
class _Row:
    line: int
    rgb: str
    depth: str
    sequence: str
    camera: str
    timestamp: float | None = None  # seconds, where the manifest has a timestamp column


class TraversalSet:
    """An RGB-D traversal set described by ``ROOT/manifest.csv``.

    The manifest and every camera file it names are validated at construction (all problems are
    reported together, with file and line). Frame files are read by :meth:`frame`; a missing or
    broken file raises :class:`FrameError` naming the file and its manifest line. With
    ``check_files=True`` missing files are reported at construction as well. A path that leaves
    ``root`` (absolute, ``..``, a symlink out) is refused unless ``allow_outside_root``.
    """

    def __init__(self, root: str | os.PathLike, manifest: str = MANIFEST, check_files: bool = False,
                 allow_outside_root: bool = False) -> None:
        self.root = Path(root)
        self.manifest_path = self.root / manifest
        self.allow_outside_root = bool(allow_outside_root)
        self._rows = self._read_manifest()
        self._cameras = self._load_cameras()
        for warning in set(self.warnings) - _WARNED:  # once per process, however often the set is opened
            _WARNED.add(warning)
            log.warning("%s", warning)
        problems = self._duplicate_ids()
        if check_files:
            problems += [f"{self.manifest_path}, line {r.line}: {col} file {self.root / p} does not exist"
                         for r in self._rows for col, p in (("rgb", r.rgb), ("depth", r.depth))
                         if not (self.root / p).is_file()]
        if problems:
            raise DatasetError(_listing(problems, self.manifest_path))

    def _read_manifest(self) -> list[_Row]:
        path = self.manifest_path
        if not path.is_file():
            raise DatasetError(f"manifest {path} does not exist (build one with 'gaft data index {self.root}')")
        try:
            manifest = read_manifest(path, MANIFEST_COLUMNS, OPTIONAL_COLUMNS, form=HEADER_FORM, allow_unknown=False)
        except ManifestFileError as exc:
            raise DatasetError(str(exc)) from exc
        problems = [f"{path}, line {line}: {message}" for line, message in manifest.problems]
        if not manifest.header_ok:
            raise DatasetError(problems[0])
        guard = None if self.allow_outside_root else RootGuard(self.root)
        rows = []
        for entry in manifest.lines:
            line, get = entry.line, entry.values
            for name in MANIFEST_COLUMNS:
                if not get[name]:
                    problems.append(f"{path}, line {line}: empty {name!r} path")
            if get["rgb"] and Path(get["rgb"]).suffix.lower() not in RGB_SUFFIXES:
                problems.append(f"{path}, line {line}: rgb {get['rgb']!r} must be one of {RGB_SUFFIXES}")
            if get["depth"] and Path(get["depth"]).suffix.lower() not in DEPTH_SUFFIXES:
                problems.append(f"{path}, line {line}: depth {get['depth']!r} must be one of {DEPTH_SUFFIXES}")
            stamp = timestamp_problem(get.get("timestamp", ""))
            if stamp:
                problems.append(f"{path}, line {line}: {stamp}")
            for name in (n for n in ("rgb", "depth", "camera") if guard is not None and get.get(n)):
                outside = guard.problem(get[name])
                if outside:
                    problems.append(f"{path}, line {line}: {name} path {get[name]!r} leaves the dataset root "
                                    f"{self.root}: {outside}")
            rows.append(_Row(line, get["rgb"], get["depth"], get.get("sequence", ""),
                             get.get("camera") or DEFAULT_CAMERA, float(get["timestamp"]) if get.get("timestamp")
                             and not stamp else None))
        if problems:
            hint = f"\n({OUTSIDE_ROOT_HINT})" if any("leaves the dataset root" in p for p in problems) else ""
            raise DatasetError(_listing(problems, path) + hint)
        if not rows:
            raise DatasetError(f"{path}: no frames listed")
        return rows

    def _load_cameras(self) -> dict[str, CameraFile]:
        cameras, problems = {}, []
        for name in sorted({r.camera for r in self._rows}):
            first = next(r.line for r in self._rows if r.camera == name)
            try:
                cameras[name] = load_camera(self.root / name)
            except DatasetError as exc:
                problems.append(f"{exc} (named by {self.manifest_path}, line {first})")
        if problems:
            raise DatasetError("\n".join(problems))
        return cameras

    def _duplicate_ids(self) -> list[str]:
        seen: dict[str, int] = {}
        problems = []
        for r in self._rows:
            fid = Path(r.rgb).stem
            if fid in seen:
                problems.append(f"{self.manifest_path}, line {r.line}: frame id {fid!r} (the RGB file stem) also on "
                                f"line {seen[fid]}; frame ids must be unique")
            else:
                seen[fid] = r.line
        return problems

    def __len__(self) -> int:
        return len(self._rows)

    @property
    def frame_ids(self) -> list[str]:
        return [Path(r.rgb).stem for r in self._rows]

    @property
    def timestamps(self) -> list[float | None]:
        """Timestamp of every frame in seconds, in manifest order (None where the manifest gives none)."""
        return [r.timestamp for r in self._rows]

    @property
    def sequences(self) -> list[str]:
        """Sequence of every frame, in manifest order ('' where the manifest has none)."""
        return [r.sequence for r in self._rows]

    def camera(self, i: int) -> Camera:
        """Camera of frame ``i``'s full-size images."""
        return self._cameras[self._rows[i].camera].camera

    def camera_file(self, i: int) -> CameraFile:
        return self._cameras[self._rows[i].camera]

    def files(self, i: int) -> dict[str, str]:
        """Paths of frame ``i``'s files as the manifest gives them (relative to the root): rgb, depth, camera."""
        row = self._rows[i]
        return {"rgb": row.rgb, "depth": row.depth, "camera": row.camera}

    @property
    def camera_files(self) -> dict[str, CameraFile]:
        """Every camera file the manifest names, by its path relative to the root."""
        return dict(self._cameras)

    @property
    def warnings(self) -> list[str]:
        """What the camera files hold that is accepted but suspicious (unknown keys, principal point off the image)."""
        return [w for name in sorted(self._cameras) for w in self._cameras[name].warnings]

    def data_record(self) -> dict:
        """What identifies the set's content for a cache made from it: the manifest's and camera files' sha256.

        Contents, not modification times: a copy of the set (to a local disk) is the same set.
        """
        return {"manifest": self.manifest_path.name, "manifest_sha256": file_sha256(self.manifest_path),
                "cameras": {name: file_sha256(self.root / name) for name in sorted(self._cameras)}}

    def location(self, i: int) -> str:
        return f"{self.manifest_path}, line {self._rows[i].line}"

    def _frame_error(self, i: int, exc: FrameError) -> FrameError:
        return FrameError(exc.reason, f"{exc} ({self.location(i)})")

    def depth(self, i: int) -> np.ndarray:
        """Depth map of frame ``i`` [H, W] float32 metres (0 invalid), checked against its camera's size."""
        row, file = self._rows[i], self.camera_file(i)
        camera, path = file.camera, self.root / row.depth
        try:
            depth = read_depth(path, file.depth)
        except FrameError as exc:
            raise self._frame_error(i, exc) from exc
        if min(depth.shape) < MIN_FRAME_SIDE:
            raise FrameError("too_small", f"depth file {path} is {depth.shape[1]}×{depth.shape[0]} pixels; a frame "
                                          f"needs at least {MIN_FRAME_SIDE}×{MIN_FRAME_SIDE} ({self.location(i)})")
        if depth.shape != camera.shape:
            raise FrameError("size_mismatch", f"depth file {path} is {depth.shape[1]}x{depth.shape[0]} but camera "
                                              f"{file.path} says {camera.width}x{camera.height} "
                                              f"({self.location(i)})")
        return depth

    def frame(self, i: int, rgb: bool = True) -> TraversalFrame:
        """Read frame ``i`` (RGB optional). Raises :class:`FrameError` naming the file and manifest line."""
        if not 0 <= i < len(self._rows):
            raise IndexError(f"frame {i} out of range: the set has {len(self._rows)} frames")
        row, camera = self._rows[i], self.camera(i)
        rgb_path, depth_path = self.root / row.rgb, self.root / row.depth
        depth = self.depth(i)
        image = None
        if rgb:
            try:
                image = read_rgb(rgb_path)
            except FrameError as exc:
                raise self._frame_error(i, exc) from exc
            if image.shape[:2] != depth.shape:
                raise FrameError("size_mismatch", f"RGB file {rgb_path} is {image.shape[1]}x{image.shape[0]} but "
                                                  f"depth file {depth_path} is {depth.shape[1]}x{depth.shape[0]} "
                                                  f"({self.location(i)})")
        return TraversalFrame(image, depth, camera, rgb_path.stem, row.sequence, rgb_path, depth_path)
