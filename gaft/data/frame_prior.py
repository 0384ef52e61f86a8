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
from gaft.data.failures import (  # the reasons, their summary and hints live in the failures module
    UNEXPECTED,
    FailureTally,
    prior_hints,
)
from gaft.data.preprocess import Preprocessed, preprocess
from gaft.data.rgbd import DatasetError, FrameError, TraversalSet
from gaft.errors import UserError
from gaft.io import file_sha256, write_json
from gaft.priors.cache import (
    INDEX_JSON,
    PRIOR_JSON,
    SUMMARY_JSON,
    PriorLock,
    PriorLockedError,
    PriorRecordError,
    cache_record,
    prior_file,
    read_frame_entry,
    read_index,
    record_mismatch,
    write_index,
    write_prior,
)
from gaft.priors.variants import GeometricPrior, PriorResult, limit_blas_threads

PREVIEW_DIR = "previews"
NOT_COMPUTED = "not_computed"  # a frame of the set with no npz in the folder after the run


class PriorCacheError(UserError, ValueError):
    """The output folder cannot take this job: an unreadable prior.json, one made with other parameters or by an
    older gaft, frames whose input files changed, or another run writing it."""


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

INDEX_EVERY_S = 10.0  # how often a running job rewrites inputs.json (the npz files hold the same fingerprints)


class NothingProducedError(DatasetError):
    """A run over a traversal set that left no valid prior at all.

    ``reasons`` counts the frames by failure reason and ``hints`` says what to check; the message holds
    both. ``summary`` is what was written to ``summary.json``.
    """

    def __init__(self, message: str, reasons: dict[str, int], hints: list[str], summary: dict | None = None) -> None:
        super().__init__(message)
        self.reasons, self.hints, self.summary = dict(reasons), list(hints), summary


def frame_inputs(dataset: TraversalSet, index: int, cameras: dict[str, str]) -> dict:
    """Fingerprint of what frame ``index``'s prior is computed from: its depth file (path, size, mtime_ns,
    sha256) and its camera file (path, sha256; ``cameras`` maps each camera file to its sha256).

    Raises ``OSError`` when the depth file cannot be read.
    """
    files = dataset.files(index)
    path = dataset.root / files["depth"]
    stat = path.stat()
    return {"depth": files["depth"], "size": stat.st_size, "mtime_ns": stat.st_mtime_ns, "sha256": file_sha256(path),
            "camera": files["camera"], "camera_sha256": cameras.get(files["camera"])}


def input_change(recorded: dict, dataset: TraversalSet, index: int,
                 cameras: dict[str, str]) -> tuple[str | None, dict | None]:
    """``(what changed, None)`` when frame ``index``'s inputs differ from the fingerprint ``recorded``;
    ``(None, refreshed)`` when only the depth file's mtime moved (same size and sha256: a copy), with the
    fingerprint to record instead; ``(None, None)`` when nothing changed.

    Size and mtime_ns decide without reading the file; only a file with a new mtime and the same size
    is hashed.
    """
    files = dataset.files(index)
    for key in ("depth", "camera"):
        if recorded.get(key) != files[key]:
            return f"its {key} file is now {files[key]!r}, it was {recorded.get(key)!r}", None
    if recorded.get("camera_sha256") != cameras.get(files["camera"]):
        return f"camera file {dataset.root / files['camera']} has changed", None
    path = dataset.root / files["depth"]
    try:
        stat = path.stat()
    except OSError:
        return f"depth file {path} no longer exists", None
    if stat.st_size != recorded.get("size"):
        return f"depth file {path} has changed ({recorded.get('size')} bytes then, {stat.st_size} now)", None
    if stat.st_mtime_ns == recorded.get("mtime_ns"):
        return None, None
    if file_sha256(path) != recorded.get("sha256"):
        return f"depth file {path} has changed (rewritten with other content)", None
    return None, {**recorded, "mtime_ns": stat.st_mtime_ns}


def compute_priors(data: str | os.PathLike, out: str | os.PathLike, prior: GeometricPrior, size: int = 224,
                   crop: int = 448, workers: int = 1, preview: int = 0, overwrite: bool = False,
                   allow_outside_root: bool = False, progress: bool = True) -> dict:
    """M* and W_valid of every frame of the traversal set ``data`` into ``out``; returns the summary.

    Writes ``out/prior.json`` (what made the cache), one npz per frame, ``out/inputs.json`` (each frame's
    input fingerprint), ``out/summary.json`` and, with ``preview`` = N, N preview PNGs in ``out/previews``.
    Resumable: frames with an npz are skipped. A frame whose depth or camera file changed since its npz
    was written, a folder made with other parameters or by an older gaft, and a folder another run is
    writing (``out/prior.lock``) are refused (:class:`PriorCacheError`); ``overwrite`` recomputes every
    frame instead (removing a folder's frames first when its parameters differ). A bad frame is counted
    under its reason and never stops the run. Raises :class:`gaft.data.rgbd.DatasetError` for a broken
    set, and :class:`NothingProducedError` (after writing the summary) when no frame has a valid prior.

    Args:
        allow_outside_root: accept manifest paths that leave ``data`` (absolute, ``..``, a symlink out).
    """
    dataset = TraversalSet(data, allow_outside_root=allow_outside_root)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    try:
        lock = PriorLock(out).acquire()
    except PriorLockedError as exc:
        raise PriorCacheError(str(exc)) from exc
    try:
        return _compute_locked(dataset, out, prior, size, crop, workers, preview, overwrite, progress)
    finally:
        lock.release()


def _compute_locked(dataset: TraversalSet, out: Path, prior: GeometricPrior, size: int, crop: int, workers: int,
                    preview: int, overwrite: bool, progress: bool) -> dict:
    record = cache_record(prior.params(), size, crop)
    try:  # the folder's parameters: one check, shared with the Stage 1 loader (gaft.priors.cache.record_mismatch)
        old, why = record_mismatch(out, record, "in the folder", "requested")
    except PriorRecordError as exc:
        raise PriorCacheError(str(exc)) from exc
    fresh = False
    if old is not None:
        if why and not overwrite:
            raise PriorCacheError(why if "other parameters" not in why else
                                  f"{why}; refusing to mix priors in one folder. Use another --out, or --overwrite "
                                  "to recompute every frame.")
        if why:
            # Old frames must go before the new record is written, so the folder never claims them.
            for path in out.glob("*.npz"):
                path.unlink()
            for path in (out / PREVIEW_DIR).glob("*.png"):
                path.unlink()
            (out / INDEX_JSON).unlink(missing_ok=True)
            fresh = True

    data_record = {**dataset.data_record(), "manifest_path": str(dataset.manifest_path.resolve())}
    cameras = data_record["cameras"]
    entries = {} if fresh else read_index(out)  # frame id → {"inputs", "failure", "median_depth"}
    n = len(dataset)
    previews = set()
    if preview > 0:
        previews = {int(round(i)) for i in _spread(n, preview)}
    jobs, kept, changed = [], {}, []
    for i, frame_id in enumerate(dataset.frame_ids):
        done = False
        if not overwrite and prior_file(out, frame_id).is_file():
            entry = entries.get(frame_id) or read_frame_entry(out, frame_id)
            if entry is not None and entry.get("inputs"):  # an npz without a fingerprint is computed again
                change, refreshed = input_change(entry["inputs"], dataset, i, cameras)
                if change:
                    changed.append(f"{dataset.location(i)}: frame {frame_id}: {change}")
                    continue
                kept[frame_id] = {**entry, "inputs": refreshed} if refreshed else entry
                done = True
        want_preview = i in previews and (overwrite or not (out / PREVIEW_DIR / f"{frame_id}.png").is_file())
        if not done or want_preview:
            jobs.append((i, not done, want_preview))
    if changed:
        shown = "\n  ".join(changed[:10]) + (f"\n  ... and {len(changed) - 10} more" if len(changed) > 10 else "")
        raise PriorCacheError(f"{len(changed)} of {n} frames in {out} were computed from files that have changed "
                              f"since:\n  {shown}\nRecompute with --overwrite true (every frame), or use another "
                              "--out.")
    if previews:
        (out / PREVIEW_DIR).mkdir(exist_ok=True)
    write_json(out / PRIOR_JSON, {**record, "data": data_record})
    entries.update(kept)
    write_index(out, entries)

    workers = max(1, workers)
    start = time.perf_counter()
    results = []
    flushed = time.monotonic()
    try:
        for result in _execute(jobs, dataset, prior, str(out), size, crop, cameras, workers, progress):
            results.append(result)
            if result["written"]:
                entries[result["frame"]] = {"inputs": result["inputs"], "failure": result["reason"] or "",
                                            "median_depth": result["median_depth"]}
                if time.monotonic() - flushed > INDEX_EVERY_S:
                    write_index(out, entries)
                    flushed = time.monotonic()
    finally:
        write_index(out, entries)
    seconds = time.perf_counter() - start

    written = [r for r in results if r["written"]]
    failures: dict[str, int] = {}
    for r in results:
        if r["status"] != "done" and (r["written"] or r["status"] == "error"):
            failures[r["reason"]] = failures.get(r["reason"], 0) + 1
    errors = sorted((r for r in results if r["status"] == "error"), key=lambda r: r["index"])
    # every frame of the set as the folder now holds it: its npz (kept or written), else why it has none
    tally = FailureTally()  # by reason, with the first frame's message (its file, what was expected)
    medians = []
    error_reason = {r["frame"]: r["reason"] for r in errors}
    messages = {r["frame"]: r["message"] for r in results if r.get("message")}
    for index, frame_id in enumerate(dataset.frame_ids):
        entry = entries.get(frame_id) if prior_file(out, frame_id).is_file() else None
        if entry is None:
            reason = error_reason.get(frame_id, NOT_COMPUTED)
        else:
            reason = entry.get("failure") or ""
            if entry.get("median_depth") is not None:
                medians.append(entry["median_depth"])
        if reason:
            where = f"{dataset.location(index)} (frame {frame_id})"
            message = messages.get(frame_id, "")
            tally.add(reason, message if dataset.manifest_path.name in message else f"{where}: {message}".rstrip(": "),
                      dataset.location(index).removeprefix(f"{dataset.manifest_path}, "))
    reasons = tally.as_dict()
    median_depth = round(float(np.median(medians)), 3) if medians else None
    valid = n - sum(reasons.values())
    hints = prior_hints(reasons, n, median_depth)
    summary = {
        "variant": prior.name,
        "frames": n,
        "done": len(written),
        "skipped": len(kept),
        "ok": sum(r["status"] == "done" for r in written),
        "invalid_prior": sum(r["status"] == "failed" for r in written),
        "unreadable": len(errors),
        "failures": dict(sorted(failures.items())),
        "errors": [{"frame": r["frame"], "reason": r["reason"], "message": r["message"]} for r in errors[:200]],
        "seconds": round(seconds, 3),
        "frames_per_s": round(len(written) / seconds, 2) if seconds > 0 and written else 0.0,
        "workers": workers,
        "valid_frames": valid,
        "median_depth_m": median_depth,
        "hints": hints,
    }
    write_json(out / SUMMARY_JSON, summary)
    if n and not valid:
        raise NothingProducedError(
            f"no frame of {dataset.manifest_path} has a valid prior (0 of {n}; by reason: {tally.text()}); see "
            f"{out / SUMMARY_JSON}" + "".join(f"\nhint: {h}" for h in hints), reasons, hints, summary)
    return summary


def _spread(n: int, k: int) -> list[float]:
    return list(np.linspace(0, n - 1, min(k, n))) if n else []


# worker side: module-level state and functions, so that a spawn pool can pickle them by name
_STATE: dict = {}


def _init_worker(dataset: TraversalSet, prior: GeometricPrior, out_dir: str, size: int, crop: int,
                 cameras: dict[str, str]) -> None:
    limit_blas_threads(1)
    _STATE.update(dataset=dataset, prior=prior, out=out_dir, size=size, crop=crop, cameras=cameras)


def _median_depth(depth: np.ndarray) -> float | None:
    valid = depth[depth > 0]
    return round(float(np.median(valid)), 4) if valid.size else None


def _work(job: tuple[int, bool, bool]) -> dict:
    """One frame: fingerprint, read, preprocess, prior, write. Returns a small record; never raises for bad data."""
    index, write_npz, preview = job
    dataset, prior, out = _STATE["dataset"], _STATE["prior"], _STATE["out"]
    frame_id = dataset.frame_ids[index]
    start = time.perf_counter()
    record = {"index": index, "frame": frame_id, "written": write_npz}
    try:
        # the fingerprint comes first: a file rewritten while it is read then looks changed, never unchanged
        inputs = frame_inputs(dataset, index, _STATE["cameras"])
    except OSError:
        inputs = None  # the read below reports the missing or unreadable file
    try:
        pre, result = compute_frame_prior(dataset, index, prior, _STATE["size"], _STATE["crop"])
    except FrameError as exc:
        return {**record, "status": "error", "reason": exc.reason, "message": str(exc), "written": False}
    except Exception as exc:  # a frame no reader anticipated must not stop the run either
        return {**record, "status": "error", "reason": UNEXPECTED, "written": False,
                "message": f"{dataset.location(index)}: {type(exc).__name__}: {exc}"}
    if write_npz:
        write_prior(out, frame_id, result.prior, result.valid, result.failure, inputs)
    if preview:
        from gaft.priors.preview import save_preview

        plane = result.plane
        title = f"{frame_id}" + (f"  plane n={tuple(round(v, 3) for v in plane.normal)} δ={plane.offset:.3f} m"
                                 if plane else "")
        save_preview(Path(out) / PREVIEW_DIR / f"{frame_id}.png", pre.rgb, pre.depth, result, title)
    status = "failed" if result.failure else "done"
    return {**record, "status": status, "reason": result.failure, "message": result.detail, "inputs": inputs,
            "median_depth": _median_depth(pre.depth), "seconds": time.perf_counter() - start}


def _execute(jobs, dataset: TraversalSet, prior, out: str, size: int, crop: int, cameras: dict[str, str],
             workers: int, progress: bool):
    """Yield one record per job, in this process or a spawn pool; with a progress bar when ``progress``."""
    if not jobs:
        return
    with _progress_bar(progress, len(jobs)) as advance:
        if workers == 1 or len(jobs) == 1:
            _init_worker(dataset, prior, out, size, crop, cameras)
            for count, job in enumerate(jobs, 1):
                result = _work(job)
                advance(count)
                yield result
            return
        import multiprocessing as mp

        chunk = max(1, min(32, len(jobs) // (workers * 8)))
        pool = mp.get_context("spawn").Pool(workers, initializer=_init_worker,
                                            initargs=(dataset, prior, out, size, crop, cameras))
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
