"""Decoding, undistorting and writing frames, in this process or in worker processes.

The main process reads the bag (one reader per bag) and hands each selected frame's message fields to
:func:`write_frame`; with ``workers > 1`` that runs in a pool of spawned processes, with a bounded
number of frames in flight so that memory stays flat on long bags. Every file is written atomically
(:func:`gaft.io.atomic_write`), colour before depth: a frame is complete when its last file (depth, or
colour for an RGB-only set) exists, which is what a resumed run checks.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Executor, Future, ProcessPoolExecutor, as_completed, wait
from contextlib import contextmanager
from dataclasses import dataclass

import cv2
import numpy as np

from gaft.data.bags.camera_info import CameraModel
from gaft.data.bags.images import (
    EncodingError,
    ImageData,
    decode_colour,
    decode_depth_mm,
    encode_colour,
    encode_depth,
)
from gaft.io import atomic_write


@dataclass(frozen=True)
class FrameJob:
    """One frame to write: its messages' fields and where its files go.

    ``rgb_bytes`` is set instead of decoding when a JPEG message is written as it is. ``size`` is the
    (width, height) every image must have; ``camera`` is the recorded camera when the images are to be
    undistorted. ``where`` names the frame's messages for error messages.
    """

    frame_id: str
    where: str
    rgb: ImageData
    rgb_path: str
    rgb_format: str  # "png", "jpeg" or "copy" (the JPEG message's bytes as they are)
    size: tuple[int, int]
    depth: ImageData | None = None
    depth_path: str | None = None
    jpeg_quality: int = 95
    camera: CameraModel | None = None


@dataclass(frozen=True)
class FrameResult:
    frame_id: str
    ok: bool
    reason: str = ""  # "decode_error", "size_mismatch"
    message: str = ""
    seconds: float = 0.0


_MAPS: dict[CameraModel, tuple[np.ndarray, np.ndarray]] = {}


def _maps(camera: CameraModel) -> tuple[np.ndarray, np.ndarray]:
    if camera not in _MAPS:
        from gaft.data.bags.camera_info import undistort_maps

        _MAPS.clear()  # one camera per bag: keep the current one only
        _MAPS[camera] = undistort_maps(camera)
    return _MAPS[camera]


class SizeMismatch(EncodingError):
    """A decoded image whose size differs from the camera's."""


def _check_size(image: np.ndarray, job: FrameJob, what: str) -> None:
    size = (int(image.shape[1]), int(image.shape[0]))
    if size != job.size:
        raise SizeMismatch(f"{what} image is {size[0]}x{size[1]}, expected {job.size[0]}x{job.size[1]} like the "
                            "camera_info and the other images")


def write_frame(job: FrameJob) -> FrameResult:
    """Decode, check, undistort and write one frame; a bad message gives a failed result, never an exception."""
    start = time.perf_counter()
    try:
        if job.rgb_format == "copy":
            rgb_bytes = job.rgb.data.tobytes()
            colour = cv2.imdecode(job.rgb.data, cv2.IMREAD_GRAYSCALE)  # for its size only
            if colour is None:
                raise EncodingError("the JPEG data cannot be decoded (corrupt or truncated?)")
            _check_size(colour, job, "colour")
        else:
            colour = decode_colour(job.rgb)
            _check_size(colour, job, "colour")
            if job.camera is not None:
                map_x, map_y = _maps(job.camera)
                colour = cv2.remap(colour, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            rgb_bytes = encode_colour(colour, job.rgb_format, job.jpeg_quality)
        depth_bytes = None
        if job.depth is not None:
            depth = decode_depth_mm(job.depth)
            _check_size(depth, job, "depth")
            if job.camera is not None:
                map_x, map_y = _maps(job.camera)
                # nearest neighbour: never blend depths across an edge or into invalid zeros
                depth = cv2.remap(depth, map_x, map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
            depth_bytes = encode_depth(depth)
    except EncodingError as exc:
        reason = "size_mismatch" if isinstance(exc, SizeMismatch) else "decode_error"
        return FrameResult(job.frame_id, False, reason, f"{job.where}: {exc}")
    atomic_write(job.rgb_path, rgb_bytes)
    if depth_bytes is not None:
        atomic_write(job.depth_path, depth_bytes)
    return FrameResult(job.frame_id, True, seconds=time.perf_counter() - start)


def _init_worker() -> None:
    cv2.setNumThreads(1)  # one process per core; OpenCV's own threads would only compete


@contextmanager
def frame_pool(workers: int) -> Iterator[Executor | None]:
    """A pool of ``workers`` spawned processes for :func:`run_jobs`, or None (this process) for one worker."""
    if workers <= 1:
        yield None
        return
    import multiprocessing as mp

    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_init_worker) as pool:
        yield pool


def run_jobs(jobs: Iterable[FrameJob], pool: Executor | None = None, in_flight: int = 8) -> Iterator[FrameResult]:
    """Results of ``jobs`` in completion order: in this process (``pool`` None) or in the pool's processes.

    ``jobs`` is consumed lazily, with at most ``in_flight`` frames submitted and not yet done, so that a
    long bag is never held in memory.
    """
    if pool is None:
        for job in jobs:
            yield write_frame(job)
        return
    pending: set[Future] = set()
    for job in jobs:
        pending.add(pool.submit(write_frame, job))
        if len(pending) >= in_flight:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for future in done:
                yield future.result()
    for future in as_completed(pending):
        yield future.result()


class ProgressBar:
    """A rich progress bar with one line per bag (frames done of frames to do, frames/s), or nothing."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self._progress = None

    def __enter__(self) -> ProgressBar:
        if self.enabled:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

            self._progress = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                                      TextColumn("{task.fields[rate]}"), TimeRemainingColumn())
            self._progress.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        if self._progress is not None:
            self._progress.__exit__(*exc)

    def track(self, results: Iterable[FrameResult], description: str, total: int) -> Iterator[FrameResult]:
        """``results`` as they come, advancing a line of the bar."""
        if self._progress is None:
            yield from results
            return
        task = self._progress.add_task(description, total=total, rate="")
        start = time.perf_counter()
        for count, result in enumerate(results, 1):
            elapsed = time.perf_counter() - start
            self._progress.update(task, advance=1, rate=f"{count / elapsed:.1f} frames/s" if elapsed > 0 else "")
            yield result
