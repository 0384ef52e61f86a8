"""Frames per second of the synthetic traversal corpus (640×480 RGB + 16-bit depth, PNGs written).

Usage: python bench/synth.py [--frames N] [--workers 1 2]

Renders the same traversal sequences with each worker count into a temporary folder and prints
frames/s (wall clock), counting layout, ray casting, shading, the depth sensor model and PNG encoding.
It also prints CPU milliseconds per frame: on a shared machine the wall clock measures the neighbours
too, and cores / CPU-time is what the same work gives on that many free cores.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import tempfile
import time
from pathlib import Path

from gaft.data.synth.corpus import SequenceSpec, build_tables, render_sequence


def _job(args):
    out, spec = args
    cpu = time.process_time()
    render_sequence(out, spec, seed=0, resume=False)
    return spec.n_frames, time.process_time() - cpu


def bench(frames: int, workers: int, per_sequence: int = 10) -> tuple[float, float]:
    """(wall-clock frames/s, CPU ms per frame) for ``frames`` traversal frames on ``workers`` processes."""
    specs = [SequenceSpec("traversal", "traversal", i, per_sequence) for i in range(max(1, frames // per_sequence))]
    build_tables()  # once per process before the clock starts, as in a generation run (shared by fork)
    with tempfile.TemporaryDirectory() as tmp:
        for sub in ("traversal/rgb", "traversal/depth"):
            (Path(tmp) / sub).mkdir(parents=True)
        tasks = [(tmp, s) for s in specs]
        start = time.perf_counter()
        if workers == 1:
            results = list(map(_job, tasks))
        else:
            with mp.get_context("fork").Pool(workers) as pool:
                results = list(pool.imap_unordered(_job, tasks))
        wall = time.perf_counter() - start
    done = sum(n for n, _ in results)
    return done / wall, 1000 * sum(c for _, c in results) / done


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--smoke", action="store_true", help="tiny sizes, seconds: checks the script runs (CI)")
    args = parser.parse_args()
    if args.smoke:
        args.frames, args.workers = 2, [1]
    for w in args.workers:
        fps, cpu_ms = bench(args.frames, w)
        print(f"workers={w}: {fps:.1f} frames/s wall; {cpu_ms:.0f} CPU ms/frame "
              f"(= {1000 * w / cpu_ms:.1f} frames/s on {w} free core{'s' if w > 1 else ''})")


if __name__ == "__main__":
    main()
