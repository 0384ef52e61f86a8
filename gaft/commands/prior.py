"""``gaft prior``: compute the geometric prior M* and W_valid of every frame of a traversal set."""

from __future__ import annotations

import argparse
import sys

HELP = "compute the geometric prior M* (and W_valid) of every frame of an RGB-D traversal set"

PREVIEW_DIR = "previews"
SIZE, CROP = 224, 448  # SPEC §3


def configure(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Compute M* and W_valid at 224x224 for every frame of ROOT/manifest.csv: one DIR/<frame id>.npz per "
        "frame, DIR/prior.json (the parameters; a later run with other parameters refuses to mix unless "
        "--overwrite), DIR/summary.json. Resumable: frames with an npz are skipped. A bad frame is counted "
        "under its reason and never stops the run."
    )
    parser.add_argument("--data", required=True, metavar="ROOT", help="traversal set folder (holds manifest.csv)")
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder")
    parser.add_argument("--variant", default="proximity", help="registered prior (default: proximity)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="params",
                        help="prior parameter, repeatable (e.g. --set lam=0.5 --set e_max=0.4); values are YAML")
    parser.add_argument("--seed", type=int, default=None, help="prior seed (RANSAC draws come from seed and frame id)")
    parser.add_argument("--workers", type=int, default=1, help="processes (default: 1, in this process)")
    parser.add_argument("--preview", type=int, default=0, metavar="N",
                        help="write N preview PNGs (RGB | depth | height | M*) to DIR/previews")
    parser.add_argument("--overwrite", action="store_true",
                        help="recompute every frame; with changed parameters the old npz files are removed first")


def parse_params(items: list[str]) -> dict:
    """``["lam=0.5", "max_tilt_deg=null"]`` → ``{"lam": 0.5, "max_tilt_deg": None}`` (values parsed as YAML)."""
    import yaml

    params = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"--set {item!r}: expected KEY=VALUE")
        params[key.strip()] = yaml.safe_load(value) if value.strip() else None
    return params


# worker side ----------------------------------------------------------------------------------
_STATE: dict = {}


def _init_worker(root: str, prior, out_dir: str) -> None:
    from gaft.data.rgbd import TraversalSet
    from gaft.priors.variants import limit_blas_threads

    limit_blas_threads(1)
    _STATE.update(dataset=TraversalSet(root), prior=prior, out=out_dir)


def _work(job: tuple[int, bool, bool]) -> dict:
    """One frame: read, preprocess, prior, write. Returns a small record; never raises for bad data."""
    import time
    from pathlib import Path

    from gaft.data.rgbd import FrameError
    from gaft.priors.cache import write_prior
    from gaft.priors.variants import compute_prior

    index, write_npz, preview = job
    dataset, prior, out = _STATE["dataset"], _STATE["prior"], _STATE["out"]
    frame_id = dataset.frame_ids[index]
    start = time.perf_counter()
    record = {"index": index, "frame": frame_id, "written": write_npz}
    try:
        frame = dataset.frame(index)
        pre, result = compute_prior(prior, frame.rgb, frame.depth, frame.intrinsics, frame_id, size=SIZE, crop=CROP)
    except FrameError as exc:
        return {**record, "status": "error", "reason": exc.reason, "message": str(exc), "written": False}
    except Exception as exc:  # a frame no reader anticipated must not stop the run either
        return {**record, "status": "error", "reason": "unexpected_error", "written": False,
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


# main side ------------------------------------------------------------------------------------


def _fail(message: str) -> int:
    print(f"gaft prior: {message}", file=sys.stderr)
    return 2


def run(args: argparse.Namespace) -> int:
    import time
    from pathlib import Path

    from gaft.data.rgbd import DatasetError, TraversalSet
    from gaft.io import write_json
    from gaft.priors.cache import (
        PRIOR_JSON,
        SUMMARY_JSON,
        cache_record,
        differing_keys,
        prior_file,
        read_record,
    )
    from gaft.priors.variants import build_prior
    from gaft.registry import RegistryError

    try:
        params = parse_params(args.params)
        if args.seed is not None:
            params["seed"] = args.seed
        prior = build_prior(args.variant, **params)
    except (ValueError, TypeError, RegistryError) as exc:
        return _fail(str(exc))
    try:
        dataset = TraversalSet(args.data)
    except DatasetError as exc:
        return _fail(str(exc))

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    record = cache_record(prior.params(), SIZE, CROP)
    try:
        old = read_record(out)
    except ValueError as exc:
        return _fail(str(exc))
    if old is not None and old != record:
        keys = differing_keys(old, record)
        if not args.overwrite:
            changes = ", ".join(f"{k}" for k in keys)
            return _fail(f"{out / PRIOR_JSON} was made with other parameters (differing: {changes}); refusing to "
                         "mix priors in one folder. Use another --out, or --overwrite to recompute every frame.")
        # Old frames must go before the new record is written, so the folder never claims them.
        for path in out.glob("*.npz"):
            path.unlink()
        for path in (out / PREVIEW_DIR).glob("*.png"):
            path.unlink()
    write_json(out / PRIOR_JSON, record)

    n = len(dataset)
    previews = set()
    if args.preview > 0:
        previews = {int(round(i)) for i in _spread(n, args.preview)}
        (out / PREVIEW_DIR).mkdir(exist_ok=True)
    jobs, skipped = [], 0
    for i, frame_id in enumerate(dataset.frame_ids):
        done = not args.overwrite and prior_file(out, frame_id).is_file()
        skipped += done
        want_preview = i in previews and (args.overwrite or not (out / PREVIEW_DIR / f"{frame_id}.png").is_file())
        if not done or want_preview:
            jobs.append((i, not done, want_preview))

    start = time.perf_counter()
    results = list(_execute(jobs, args.data, prior, out, max(1, args.workers)))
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
        "workers": max(1, args.workers),
    }
    write_json(out / SUMMARY_JSON, summary)
    _report(summary, out)
    return 0


def _spread(n: int, k: int) -> list[float]:
    import numpy as np

    return list(np.linspace(0, n - 1, min(k, n))) if n else []


def _execute(jobs, root, prior, out, workers):
    """Yield one record per job with a progress bar; in this process or a spawn pool."""
    import time

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    if not jobs:
        return
    columns = (TextColumn("[bold]prior"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[rate]}"),
               TimeRemainingColumn())
    with Progress(*columns) as progress:
        task = progress.add_task("prior", total=len(jobs), rate="")
        start = time.perf_counter()

        def advance(count: int) -> None:
            elapsed = time.perf_counter() - start
            progress.update(task, advance=1, rate=f"{count / elapsed:.1f} frames/s" if elapsed > 0 else "")

        if workers == 1 or len(jobs) == 1:
            _init_worker(str(root), prior, str(out))
            for count, job in enumerate(jobs, 1):
                result = _work(job)
                advance(count)
                yield result
            return
        import multiprocessing as mp

        chunk = max(1, min(32, len(jobs) // (workers * 8)))
        pool = mp.get_context("spawn").Pool(workers, initializer=_init_worker, initargs=(str(root), prior, str(out)))
        with pool:
            for count, result in enumerate(pool.imap_unordered(_work, jobs, chunksize=chunk), 1):
                advance(count)
                yield result


def _report(summary: dict, out) -> None:
    print(f"prior {summary['variant']}: {summary['done']} frames computed ({summary['ok']} valid, "
          f"{summary['invalid_prior']} with an invalid prior), {summary['skipped']} already done, "
          f"{summary['unreadable']} unreadable, {summary['seconds']:.1f} s ({summary['frames_per_s']} frames/s) "
          f"-> {out}")
    if summary["failures"]:
        print("failures by reason: " + ", ".join(f"{k}: {v}" for k, v in summary["failures"].items()))
    for error in summary["errors"][:10]:
        print(f"  {error['frame']}: {error['message']}", file=sys.stderr)
    if summary["unreadable"] > 10:
        print(f"  ... {summary['unreadable'] - 10} more in summary.json", file=sys.stderr)
