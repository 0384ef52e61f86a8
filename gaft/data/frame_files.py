"""Reading one frame's files (docs/method.md §2.1): a depth map as float32 metres, an RGB image as uint8.

Depth is a 16-bit PNG (metres = value × the camera file's ``depth_scale``) or a ``.npy`` float array of
metres; invalid depth (0, NaN, ±inf, negative, at or beyond ``depth_max``) becomes 0. A PNG or JPEG is
judged by its header before it is decoded (a truncated file, a header beyond the pixel limit). Every
problem raises :class:`FrameError`, whose ``reason`` lets a long run count frames instead of stopping;
:class:`gaft.data.rgbd.TraversalSet` adds the manifest line to the message.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from gaft.data.image_header import ImageHeaderError, image_header
from gaft.errors import UserError
from gaft.io import numpy_file_problem


class FrameError(UserError, ValueError):
    """A problem with one frame's files. ``reason`` is a short code used to count failures."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


@dataclass(frozen=True)
class DepthEncoding:
    """How a camera file says its depth is stored."""

    scale: float = 0.001  # metres per stored unit of a 16-bit depth PNG
    max: float | None = None  # depth at or beyond this (metres) is invalid


def _decode(path: Path, what: str) -> np.ndarray:
    if not path.is_file():
        raise FrameError("missing_file", f"{what} file {path} does not exist")
    if path.suffix.lower() in (".png", ".jpg", ".jpeg"):  # judged by the header first: truncation, a decode bomb
        try:
            image_header(path)
        except ImageHeaderError as exc:
            raise FrameError("unreadable_file", f"{what} file {path} is not a readable image: {exc}") from exc
    try:
        buffer = np.fromfile(path, dtype=np.uint8)
    except OSError as exc:
        raise FrameError("unreadable_file", f"{what} file {path} cannot be read: {exc}") from exc
    image = cv2.imdecode(buffer, cv2.IMREAD_UNCHANGED) if buffer.size else None
    if image is None:
        raise FrameError("unreadable_file", f"{what} file {path} is not a readable image (corrupt or truncated?)")
    return image


def read_depth(path: str | os.PathLike, encoding: DepthEncoding) -> np.ndarray:
    """Depth map [H, W] float32 metres, 0 where invalid, from a 16-bit PNG or a float .npy file."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".npy":
        if not path.is_file():
            raise FrameError("missing_file", f"depth file {path} does not exist")
        try:
            problem = numpy_file_problem(path, "npy")
            if problem:
                raise FrameError("unreadable_file", f"depth file {path} is not a readable .npy array: {problem}")
            raw = np.load(path, allow_pickle=False)
        except (OSError, EOFError) as exc:
            raise FrameError("unreadable_file", f"depth file {path} is not a readable .npy array: {exc}") from exc
        except ValueError as exc:
            if "allow_pickle" in str(exc):
                raise FrameError("bad_depth_format", f"depth file {path} holds Python objects (an object array, "
                                                     "never unpickled); expected a 2-D float array of metres") from exc
            raise FrameError("unreadable_file", f"depth file {path} is not a readable .npy array: {exc}") from exc
        if raw.ndim != 2 or not np.issubdtype(raw.dtype, np.floating):
            raise FrameError("bad_depth_format", f"depth file {path}: expected a 2-D float array of metres, "
                                                 f"got dtype {raw.dtype} with shape {raw.shape}")
        depth = raw.astype(np.float32, copy=True)
    elif suffix == ".png":
        raw = _decode(path, "depth")
        if raw.dtype == np.uint8:
            raise FrameError("bad_depth_format", f"depth file {path} is an 8-bit image: looks like a "
                                                 "visualisation, not depth: expected 16-bit")
        if raw.dtype != np.uint16 or raw.ndim != 2:
            raise FrameError("bad_depth_format", f"depth file {path}: expected a single-channel 16-bit PNG, got "
                                                 f"dtype {raw.dtype} with {1 if raw.ndim == 2 else raw.shape[2]} "
                                                 "channels")
        depth = raw.astype(np.float32) * np.float32(encoding.scale)
    else:
        raise FrameError("bad_depth_format", f"depth file {path}: expected a .png (16-bit) or .npy file")
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(depth) & (depth > 0)
        if encoding.max is not None:
            valid &= depth < encoding.max
    depth[~valid] = 0.0
    return depth


def read_rgb(path: str | os.PathLike) -> np.ndarray:
    """RGB image [H, W, 3] uint8 (grey images are repeated, alpha is dropped)."""
    path = Path(path)
    image = _decode(path, "RGB")
    if image.dtype != np.uint8:
        raise FrameError("bad_rgb_format", f"RGB file {path}: expected an 8-bit image, got dtype {image.dtype}")
    if image.ndim == 2:
        return np.repeat(image[:, :, None], 3, axis=2)
    if image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)  # OpenCV decodes to BGR
