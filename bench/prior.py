"""Throughput of the geometric prior M* (docs/method.md §4) on 480x640 depth frames.

Measured: shared preprocessing (crop, nearest resize, intrinsics), RANSAC ground plane, signed
height and Eq. 1; not measured: file reading. Frames are generated here (a pitched camera over flat
ground with box obstacles, depth noise growing with z², dropout, a range limit). Runs with 1 and 2
worker processes; with Open3D installed, the same frames also go through Open3D's
``segment_plane(0.02, 3, 256)`` with the same NumPy M*, and the ratio is printed last.

    python bench/prior.py [--frames 32] [--seconds 2] [--workers 1 2]
"""

from __future__ import annotations

import argparse
import math
import os
import time

import numpy as np

H, W = 480, 640
FX = FY = 525.0
CX, CY = 319.5, 239.5


def make_frames(n: int, seed: int = 0) -> list[np.ndarray]:
    """``n`` depth maps [480, 640] float32 metres (0 invalid) of ground with obstacles."""
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    rays = np.stack([(u - CX) / FX, (v - CY) / FY, np.ones_like(u)], axis=-1)  # [H, W, 3]
    scenes = [_scene(rays, rng) for _ in range(max(1, n // 4))]  # ray casting is slow: 4 noise draws per scene
    noisy = []
    for i in range(n):
        depth = scenes[i % len(scenes)].copy()
        depth += rng.normal(0, 1, depth.shape).astype(np.float32) * 0.002 * np.minimum(depth, 10) ** 2
        depth[(depth > 10) | ~np.isfinite(depth) | (rng.random(depth.shape) < 0.05)] = 0
        noisy.append(depth)
    return noisy


def _scene(rays: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Noise-free depth [H, W] float32 (inf where nothing is hit) of one random scene."""
    height, pitch = rng.uniform(0.3, 0.5), math.radians(rng.uniform(15, 35))
    # camera axes in a world frame with z up: x right, y down-forward, z forward-down
    rot = np.array([[1, 0, 0], [0, -math.sin(pitch), math.cos(pitch)], [0, -math.cos(pitch), -math.sin(pitch)]])
    d = rays @ rot.T.astype(np.float32)  # [H, W, 3] world directions, camera at (0, 0, height)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(d[..., 2] < 0, -height / d[..., 2], np.inf)
        for _ in range(rng.integers(2, 6)):  # boxes: footprint corner, size, height
            lo = np.array([rng.uniform(-1.5, 1.5), rng.uniform(0.8, 5.0), -height])
            hi = lo + [rng.uniform(0.1, 0.6), rng.uniform(0.1, 0.6), rng.uniform(0.05, 0.8)]
            t1, t2 = lo / d, hi / d
            near = np.nanmax(np.minimum(t1, t2), axis=-1)
            far = np.nanmin(np.maximum(t1, t2), axis=-1)
            t = np.where((near <= far) & (near > 0) & (near < t), near, t)
    return t.astype(np.float32)


def _ours():
    from gaft.camera import Camera
    from gaft.data.frame_prior import compute_prior
    from gaft.priors import build_prior

    prior, k = build_prior("proximity"), Camera(FX, FY, CX, CY, W, H)

    def one(depth, frame_id):
        return compute_prior(prior, None, depth, k, frame_id)[1]

    return one


def _open3d():
    import open3d as o3d

    from gaft.camera import Camera
    from gaft.data.preprocess import preprocess
    from gaft.priors.geometry import oriented_plane, proximity_map, signed_height
    from gaft.priors.ransac import seed_points

    k = Camera(FX, FY, CX, CY, W, H)

    def one(depth, frame_id):
        pre = preprocess(None, depth, k)
        points = seed_points(pre.depth, pre.camera, 0.15)[:3].T.astype(np.float64)
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        (a, b, c, dd), _ = cloud.segment_plane(0.02, 3, 256)
        plane = oriented_plane(np.array([a, b, c]), dd)
        height = signed_height(pre.depth, pre.camera, plane)
        return proximity_map(pre.depth, pre.depth > 0, height, epsilon=0.05, e_max=0.5, lam=0.3, d_max=5.0)

    return one


def measure(fn, frames, seconds: float) -> tuple[int, float, float]:
    """Run ``fn`` over ``frames`` repeatedly for at least ``seconds``: (frames, wall s, CPU s)."""
    fn(frames[0], "warm-up")
    count, wall, cpu = 0, time.perf_counter(), time.process_time()
    while True:
        for i, depth in enumerate(frames):
            fn(depth, f"frame_{count + i}")
        count += len(frames)
        if time.perf_counter() - wall >= seconds:
            return count, time.perf_counter() - wall, time.process_time() - cpu


_WORKER: dict = {}


def _init(n: int) -> None:
    from gaft.priors import limit_blas_threads

    limit_blas_threads(1)
    _WORKER.update(frames=make_frames(n), fn=_ours())
    _WORKER["fn"](_WORKER["frames"][0], "warm-up")


def _chunk(seconds: float) -> tuple[int, float, float]:
    return measure(_WORKER["fn"], _WORKER["frames"], seconds)


def run_pool(workers: int, n: int, seconds: float) -> tuple[float, float]:
    """Aggregate frames/s of ``workers`` spawn processes running at once, and CPU ms per frame."""
    import multiprocessing as mp

    with mp.get_context("spawn").Pool(workers, initializer=_init, initargs=(n,)) as pool:
        pool.map(_chunk, [0.05] * workers)  # every worker initialised and warm before timing
        start = time.perf_counter()
        results = pool.map(_chunk, [seconds] * workers)
        wall = time.perf_counter() - start
    frames = sum(r[0] for r in results)
    return frames / wall, 1e3 * sum(r[2] for r in results) / frames


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=32, help="distinct generated frames (cycled)")
    parser.add_argument("--seconds", type=float, default=2.0, help="timing window per configuration")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--smoke", action="store_true", help="tiny sizes, seconds: checks the script runs (CI)")
    args = parser.parse_args()
    if args.smoke:
        args.frames, args.seconds, args.workers = 4, 0.2, [1]

    from gaft.priors import limit_blas_threads

    limit_blas_threads(1)
    frames = make_frames(args.frames)
    valid = np.mean([(f > 0).mean() for f in frames])
    print(f"prior benchmark: {args.frames} frames {W}x{H} ({valid:.0%} valid depth), {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.2f}")
    ours = _ours()
    failures = sum(ours(f, f"check_{i}").failure is not None for i, f in enumerate(frames))
    print(f"frames whose prior failed: {failures}/{len(frames)}")
    rates = {}
    for workers in args.workers:
        if workers == 1:
            count, wall, cpu = measure(ours, frames, args.seconds)
            rate, cpu_ms = count / wall, 1e3 * cpu / count
        else:
            rate, cpu_ms = run_pool(workers, args.frames, args.seconds)
        rates[workers] = rate
        print(f"gaft proximity, {workers} worker(s): {rate:8.1f} frames/s  ({cpu_ms:.2f} ms CPU per frame)")
    try:
        other = _open3d()
    except ImportError:
        print("open3d is not installed: Open3D segment_plane comparison skipped")
        return
    count, wall, cpu = measure(other, frames, args.seconds)
    theirs = count / wall
    print(f"Open3D segment_plane + NumPy M*, 1 worker: {theirs:8.1f} frames/s  ({1e3 * cpu / count:.2f} ms CPU)")
    if 1 in rates:
        print(f"ours / Open3D throughput (1 worker): {rates[1] / theirs:.2f}")


if __name__ == "__main__":
    main()
