"""Frame → prior: read an RGB-D frame, run the shared preprocessing, then a prior variant (docs/method.md §3, §4).

:func:`compute_frame_prior` is the one path from a frame of a :class:`TraversalSet` to M* and W_valid;
the Stage 1 loader workers call it, and so does :func:`compute_priors`, the resumable job behind
``gaft prior`` that writes one ``DIR/<frame id>.npz`` per frame (see :mod:`gaft.priors.cache`).
"""

from __future__ import annotations

import os
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from gaft.camera import Camera
from gaft.data.preprocess import Preprocessed, preprocess
from gaft.data.rgbd import FrameError, TraversalSet
from gaft.io import write_json
from gaft.priors.cache import (
    PRIOR_JSON,
    SUMMARY_JSON,
    cache_record,
    prior_file,
    read_record,
    write_prior,
)
from gaft.priors.variants import GeometricPrior, PriorResult, limit_blas_threads
from gaft.records import differing_keys

PREVIEW_DIR = "previews"
UNEXPECTED = "unexpected_error"  # reason of a frame that failed in a way no reader anticipated


class PriorCacheError(ValueError):
    """The output folder cannot take this job: an unreadable prior.json, or one made with other parameters."""


def compute_prior(prior: GeometricPrior, rgb: np.ndarray | None, depth: np.ndarray, camera: Camera,
                  frame_id: str, size: int = 224, crop: int = 448) -> tuple[Preprocessed, PriorResult]:
    """Shared preprocessing (crop, resize, camera) then the prior.

    ``rgb``: [H, W, 3] uint8 or None; ``depth``: [H, W] float32 metres, 0 invalid (as the readers return it);
    ``camera`` of the full-size images. Returns the preprocessed frame and M* at ``size``.
    """
    pre = preprocess(rgb, depth, camera, size=size, crop=crop)
    return pre, prior(pre.depth, pre.camera, frame_id)


def compute_frame_prior(dataset: TraversalSet, index: int, prior: GeometricPrior, size: int,
                        crop: int) -> tuple[Preprocessed, PriorResult]:
    """Frame ``index`` of ``dataset`` read (RGB and depth), preprocessed to ``size`` and its prior computed.

    Raises :class:`FrameError` when the frame's files cannot be read; a frame whose prior fails is a
    result with ``failure`` set, not an error.
    """
    frame = dataset.frame(index)
    return compute_prior(prior, frame.rgb, frame.depth, frame.camera, dataset.frame_ids[index], size=size,
                         crop=crop)


# the resumable job ----------------------------------------------------------------------------


def compute_priors(data: str | os.PathLike, out: str | os.PathLike, prior: GeometricPrior, size: int = 224,
                   crop: int = 448, workers: int = 1, preview: int = 0, overwrite: bool = False,
                   progress: bool = True) -> dict:
    """M* and W_valid of every frame of the traversal set ``data`` into ``out``; returns the summary.

    Writes ``out/prior.json`` (what made the cache), one npz per frame, ``out/summary.json`` and, with
    ``preview`` = N, N preview PNGs in ``out/previews``. Resumable: frames with an npz are skipped. A
    folder made with other parameters is refused (:class:`PriorCacheError`) unless ``overwrite``, which
    removes its frames first. A bad frame is counted under its reason and never stops the run. Raises
    :class:`gaft.data.rgbd.DatasetError` for a broken set.
    """
    dataset = TraversalSet(data)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    record = cache_record(prior.params(), size, crop)
    try:
        old = read_record(out)
    except ValueError as exc:
        raise PriorCacheError(str(exc)) from exc
    if old is not None and old != record:
        keys = differing_keys(old, record)
        if not overwrite:
            changes = ", ".join(f"{k}" for k in keys)
            raise PriorCacheError(f"{out / PRIOR_JSON} was made with other parameters (differing: {changes}); "
                                  "refusing to mix priors in one folder. Use another --out, or --overwrite to "
                                  "recompute every frame.")
        # Old frames must go before the new record is written, so the folder never claims them.
        for path in out.glob("*.npz"):
            path.unlink()
        for path in (out / PREVIEW_DIR).glob("*.png"):
            path.unlink()
    write_json(out / PRIOR_JSON, record)

    n = len(dataset)
    previews = set()
    if preview > 0:
        previews = {int(round(i)) for i in _spread(n, preview)}
        (out / PREVIEW_DIR).mkdir(exist_ok=True)
    jobs, skipped = [], 0
    for i, frame_id in enumerate(dataset.frame_ids):
        done = not overwrite and prior_file(out, frame_id).is_file()
        skipped += done
        want_preview = i in previews and (overwrite or not (out / PREVIEW_DIR / f"{frame_id}.png").is_file())
        if not done or want_preview:
            jobs.append((i, not done, want_preview))

    workers = max(1, workers)
    start = time.perf_counter()
    results = list(_execute(jobs, str(data), prior, str(out), size, crop, workers, progress))
    seconds = time.perf_counter() - start

    written = [r for r in results if r["written"]]
    failures: dict[str, int] = {}
    for r in results:
        if r["status"] != "done" and (r["written"] or r["status"] == "error"):
            failures[r["reason"]] = failures.get(r["reason"], 0) + 1
    errors = sorted((r for r in results if r["status"] == "error"), key=lambda r: r["index"])
    summary = {
        "variant": prior.name,
        "frames": n,
        "done": len(written),
        "skipped": skipped,
        "ok": sum(r["status"] == "done" for r in written),
        "invalid_prior": sum(r["status"] == "failed" for r in written),
        "unreadable": len(errors),
        "failures": dict(sorted(failures.items())),
        "errors": [{"frame": r["frame"], "reason": r["reason"], "message": r["message"]} for r in errors[:200]],
        "seconds": round(seconds, 3),
        "frames_per_s": round(len(written) / seconds, 2) if seconds > 0 and written else 0.0,
        "workers": workers,
    }
    write_json(out / SUMMARY_JSON, summary)
    return summary


def _spread(n: int, k: int) -> list[float]:
    return list(np.linspace(0, n - 1, min(k, n))) if n else []


# worker side: module-level state and functions, so that a spawn pool can pickle them by name
_STATE: dict = {}


def _init_worker(root: str, prior: GeometricPrior, out_dir: str, size: int, crop: int) -> None:
    limit_blas_threads(1)
    _STATE.update(dataset=TraversalSet(root), prior=prior, out=out_dir, size=size, crop=crop)


def _work(job: tuple[int, bool, bool]) -> dict:
    """One frame: read, preprocess, prior, write. Returns a small record; never raises for bad data."""
    index, write_npz, preview = job
    dataset, prior, out = _STATE["dataset"], _STATE["prior"], _STATE["out"]
    frame_id = dataset.frame_ids[index]
    start = time.perf_counter()
    record = {"index": index, "frame": frame_id, "written": write_npz}
    try:
        pre, result = compute_frame_prior(dataset, index, prior, _STATE["size"], _STATE["crop"])
    except FrameError as exc:
        return {**record, "status": "error", "reason": exc.reason, "message": str(exc), "written": False}
    except Exception as exc:  # a frame no reader anticipated must not stop the run either
        return {**record, "status": "error", "reason": UNEXPECTED, "written": False,
                "message": f"{dataset.location(index)}: {type(exc).__name__}: {exc}"}
    if write_npz:
        write_prior(out, frame_id, result.prior, result.valid, result.failure)
    if preview:
        from gaft.priors.preview import save_preview

        plane = result.plane
        title = f"{frame_id}" + (f"  plane n={tuple(round(v, 3) for v in plane.normal)} δ={plane.offset:.3f} m"
                                 if plane else "")
        save_preview(Path(out) / PREVIEW_DIR / f"{frame_id}.png", pre.rgb, pre.depth, result, title)
    status = "failed" if result.failure else "done"
    return {**record, "status": status, "reason": result.failure, "message": result.detail,
            "seconds": time.perf_counter() - start}


def _execute(jobs, root: str, prior, out: str, size: int, crop: int, workers: int, progress: bool):
    """Yield one record per job, in this process or a spawn pool; with a progress bar when ``progress``."""
    if not jobs:
        return
    with _progress_bar(progress, len(jobs)) as advance:
        if workers == 1 or len(jobs) == 1:
            _init_worker(root, prior, out, size, crop)
            for count, job in enumerate(jobs, 1):
                result = _work(job)
                advance(count)
                yield result
            return
        import multiprocessing as mp

        chunk = max(1, min(32, len(jobs) // (workers * 8)))
        pool = mp.get_context("spawn").Pool(workers, initializer=_init_worker,
                                            initargs=(root, prior, out, size, crop))
        with pool:
            for count, result in enumerate(pool.imap_unordered(_work, jobs, chunksize=chunk), 1):
                advance(count)
                yield result


@contextmanager
def _progress_bar(enabled: bool, total: int):
    """A ``rich`` progress bar with a frames/s rate (nothing when disabled); yields ``advance(count)``."""
    if not enabled:
        yield lambda count: None
        return
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    columns = (TextColumn("[bold]prior"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[rate]}"),
               TimeRemainingColumn())
    with Progress(*columns) as bar:
        task = bar.add_task("prior", total=total, rate="")
        start = time.perf_counter()

        def advance(count: int) -> None:
            elapsed = time.perf_counter() - start
            bar.update(task, advance=1, rate=f"{count / elapsed:.1f} frames/s" if elapsed > 0 else "")

        yield advance
