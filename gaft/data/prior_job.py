"""``gaft prior``: M* and W_valid of every frame of a traversal set into a folder, resumably (docs/method.md §4).

:func:`compute_priors` locks the folder, accepts it (its ``prior.json`` made with these parameters, or
cleared with ``overwrite``), plans the frames (those whose npz is missing, or a preview wanted), runs
them in this process or a spawn pool through :func:`gaft.data.frame_prior.compute_frame_prior`, and
writes the summary. The folder's files are those of :mod:`gaft.priors.cache`.
"""

from __future__ import annotations

import os
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from gaft.data.failures import (  # the reasons, their summary and hints live in the failures module
    UNEXPECTED,
    FailureTally,
    prior_hints,
)
from gaft.data.frame_prior import compute_frame_prior, frame_inputs, input_change
from gaft.data.rgbd import DatasetError, FrameError, TraversalSet
from gaft.errors import UserError
from gaft.io import write_json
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
from gaft.priors.variants import GeometricPrior, limit_blas_threads

PREVIEW_DIR = "previews"
NOT_COMPUTED = "not_computed"  # a frame of the set with no npz in the folder after the run


class PriorCacheError(UserError, ValueError):
    """The output folder cannot take this job: an unreadable prior.json, one made with other parameters or by an
    older gaft, frames whose input files changed, or another run writing it."""


INDEX_EVERY_S = 10.0  # how often a running job rewrites inputs.json (the npz files hold the same fingerprints)


class NothingProducedError(DatasetError):
    """A run over a traversal set that left no valid prior at all.

    ``reasons`` counts the frames by failure reason and ``hints`` says what to check; the message holds
    both. ``summary`` is what was written to ``summary.json``.
    """

    def __init__(self, message: str, reasons: dict[str, int], hints: list[str], summary: dict | None = None) -> None:
        super().__init__(message)
        self.reasons, self.hints, self.summary = dict(reasons), list(hints), summary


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
    """The job once ``out`` is locked: accept the folder, plan the frames, record what the folder is, run
    the frames, then write the summary (and refuse a run that left no valid prior)."""
    record = cache_record(prior.params(), size, crop)
    fresh = _accept_folder(out, record, overwrite)
    data_record = {**dataset.data_record(), "manifest_path": str(dataset.manifest_path.resolve())}
    cameras = data_record["cameras"]
    entries = {} if fresh else read_index(out)  # frame id → {"inputs", "failure", "median_depth"}
    previews = {int(round(i)) for i in _spread(len(dataset), preview)} if preview > 0 else set()
    jobs, kept = _plan(dataset, out, entries, cameras, previews, overwrite)
    if previews:
        (out / PREVIEW_DIR).mkdir(exist_ok=True)
    write_json(out / PRIOR_JSON, {**record, "data": data_record})
    entries.update(kept)
    write_index(out, entries)

    workers = max(1, workers)
    results, seconds = _run(jobs, dataset, prior, out, size, crop, cameras, workers, progress, entries)
    tally, medians = _folder_state(dataset, out, entries, results)
    summary = _summary(prior.name, len(dataset), results, len(kept), seconds, workers, tally, medians)
    write_json(out / SUMMARY_JSON, summary)
    n = len(dataset)
    if n and not summary["valid_frames"]:
        raise NothingProducedError(
            f"no frame of {dataset.manifest_path} has a valid prior (0 of {n}; by reason: {tally.text()}); see "
            f"{out / SUMMARY_JSON}" + "".join(f"\nhint: {h}" for h in summary["hints"]), tally.as_dict(),
            summary["hints"], summary)
    return summary


def _accept_folder(out: Path, record: dict, overwrite: bool) -> bool:
    """Whether ``out`` starts empty of frames: True when its ``prior.json`` has other parameters and
    ``overwrite`` let its frames be removed; raises :class:`PriorCacheError` when the folder cannot take
    this job (an unreadable record, or other parameters without ``overwrite``)."""
    try:  # the folder's parameters: one check, shared with the Stage 1 loader (gaft.priors.cache.record_mismatch)
        old, why = record_mismatch(out, record, "in the folder", "requested")
    except PriorRecordError as exc:
        raise PriorCacheError(str(exc)) from exc
    if old is None or not why:
        return False
    if not overwrite:
        raise PriorCacheError(why if "other parameters" not in why else
                              f"{why}; refusing to mix priors in one folder. Use another --out, or --overwrite "
                              "to recompute every frame.")
    # Old frames must go before the new record is written, so the folder never claims them.
    for path in out.glob("*.npz"):
        path.unlink()
    for path in (out / PREVIEW_DIR).glob("*.png"):
        path.unlink()
    (out / INDEX_JSON).unlink(missing_ok=True)
    return True


def _plan(dataset: TraversalSet, out: Path, entries: dict, cameras: dict[str, str], previews: set[int],
          overwrite: bool) -> tuple[list[tuple[int, bool, bool]], dict]:
    """The jobs ``(index, write npz, write preview)`` of this run and the index entries of the frames kept
    as they are (their npz's inputs unchanged; a copy's new mtime refreshed). Raises
    :class:`PriorCacheError`, listing them, when frames were computed from files that have changed since."""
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
        raise PriorCacheError(f"{len(changed)} of {len(dataset)} frames in {out} were computed from files that have "
                              f"changed since:\n  {shown}\nRecompute with --overwrite true (every frame), or use "
                              "another --out.")
    return jobs, kept


def _run(jobs: list[tuple[int, bool, bool]], dataset: TraversalSet, prior: GeometricPrior, out: Path, size: int,
         crop: int, cameras: dict[str, str], workers: int, progress: bool, entries: dict) -> tuple[list[dict], float]:
    """Every job's record and the seconds they took; ``entries`` (the index) gains each npz written and is
    rewritten to ``inputs.json`` every ``INDEX_EVERY_S`` and at the end, also when the run is interrupted."""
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
    return results, time.perf_counter() - start


def _folder_state(dataset: TraversalSet, out: Path, entries: dict, results: list[dict]) -> tuple[FailureTally, list]:
    """Every frame of the set as the folder now holds it: its npz (kept or written), else why it has none.

    Returns the frames without a valid prior by reason, each reason with its first frame's message (its
    file, what was expected), and the median depths of the frames with an npz."""
    tally = FailureTally()
    medians = []
    error_reason = {r["frame"]: r["reason"] for r in results if r["status"] == "error"}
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
    return tally, medians


def _summary(variant: str, n: int, results: list[dict], skipped: int, seconds: float, workers: int,
             tally: FailureTally, medians: list) -> dict:
    """``summary.json``: this run's counts (written, failed, unreadable by reason), its speed, and the
    folder's valid frames with hints on what to check."""
    written = [r for r in results if r["written"]]
    failures: dict[str, int] = {}
    for r in results:
        if r["status"] != "done" and (r["written"] or r["status"] == "error"):
            failures[r["reason"]] = failures.get(r["reason"], 0) + 1
    errors = sorted((r for r in results if r["status"] == "error"), key=lambda r: r["index"])
    reasons = tally.as_dict()
    median_depth = round(float(np.median(medians)), 3) if medians else None
    return {
        "variant": variant,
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
        "valid_frames": n - sum(reasons.values()),
        "median_depth_m": median_depth,
        "hints": prior_hints(reasons, n, median_depth),
    }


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
