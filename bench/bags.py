"""Frames per second of ``gaft data import-bag`` on a synthetic bag (480×640 rgb8 + 16UC1 depth + camera_info).

Usage: python bench/bags.py [--frames 300] [--workers 1 2] [--ros 2] [--threads N] [--smoke]

Writes one bag with rosbags' own writer (uncompressed: a raw RealSense-like recording, about 1.5 MB a frame),
then imports it into a fresh folder with each worker count: the scan (every message deserialised, times,
encodings, camera), pairing, and the writes (colour PNG, 16-bit depth PNG, atomically). Prints wall-clock
frames/s and CPU milliseconds per frame (this process and its workers), then the speed-up of the last
worker count over the first. ``--threads 1`` limits OpenCV, OpenMP and torch to one thread in this process.
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

NS = 1_000_000_000
TOPICS = ("/camera/color/image_raw", "/camera/aligned_depth_to_color/image_raw", "/camera/color/camera_info")


def write_bag(path: Path, frames: int, ros2: bool, width: int = 640, height: int = 480) -> int:
    """A bag of ``frames`` colour, depth and camera_info messages at 30 Hz; returns its size in bytes."""
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)
    Image, Info = ts.types["sensor_msgs/msg/Image"], ts.types["sensor_msgs/msg/CameraInfo"]
    Header, Time, Roi = (ts.types[t] for t in ("std_msgs/msg/Header", "builtin_interfaces/msg/Time",
                                               "sensor_msgs/msg/RegionOfInterest"))
    fields = Info.__dataclass_fields__
    k = np.array([615.0, 0, 319.5, 0, 615.0, 239.5, 0, 0, 1])
    names = ("K", "D", "R", "P") if "K" in fields else ("k", "d", "r", "p")
    rng = np.random.default_rng(0)
    v = np.arange(height, dtype=np.float64)[:, None]
    u = np.arange(width, dtype=np.float64)[None, :]
    base = np.stack([80 + 60 * v / height + 0 * u, 100 + 40 * u / width + 0 * v, 60 + 0 * u + 0 * v], axis=2)
    ground = np.where(v > height / 2, 0.8 * 615.0 / np.maximum(v - height / 2, 1.0), 0.0) + 0 * u  # [H, W] m

    def header(ns: int):
        stamp = Time(sec=ns // NS, nanosec=ns % NS)
        return Header(seq=0, stamp=stamp, frame_id="camera") if "seq" in Header.__dataclass_fields__ else \
            Header(stamp=stamp, frame_id="camera")

    if ros2:
        from rosbags.rosbag2 import Writer

        try:
            writer = Writer(path, version=8)
        except TypeError:
            writer = Writer(path)
    else:
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
    serialize = ts.serialize_cdr if ros2 else ts.serialize_ros1
    with writer:
        conns = [writer.add_connection(t, m, typestore=ts) for t, m in
                 zip(TOPICS, (Image.__msgtype__, Image.__msgtype__, Info.__msgtype__))]
        t0 = 1_700_000_000 * NS
        for i in range(frames):
            t = t0 + i * NS // 30
            rgb = np.clip(base + rng.normal(0, 6, base.shape), 0, 255).astype(np.uint8)  # [H, W, 3]
            mm = np.clip((ground + rng.normal(0, 0.01, ground.shape)) * 1000, 0, 65535).astype(np.uint16)
            mm[ground == 0] = 0
            colour = Image(header=header(t), height=height, width=width, encoding="rgb8", is_bigendian=0,
                           step=3 * width, data=rgb.ravel())
            depth = Image(header=header(t + 2_000_000), height=height, width=width, encoding="16UC1", is_bigendian=0,
                          step=2 * width, data=mm.view(np.uint8).ravel())
            info = Info(header=header(t), height=height, width=width, distortion_model="plumb_bob",
                        binning_x=0, binning_y=0, roi=Roi(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
                        **dict(zip(names, (k, np.zeros(5), np.eye(3).ravel(), np.zeros(12)))))
            for conn, msg, lag in ((conns[0], colour, 25), (conns[1], depth, 31), (conns[2], info, 26)):
                writer.write(conn, t + lag * 1_000_000, serialize(msg, msg.__msgtype__))
    return sum(p.stat().st_size for p in ([path] if path.is_file() else path.rglob("*")))


def bench(bag: Path, workers: int) -> tuple[float, float, int]:
    """(wall-clock frames/s, CPU ms per frame of this process and its workers, frames) of one import."""
    from gaft.data.bags.import_bag import BagImportConfig, import_bags

    config = BagImportConfig(*TOPICS, workers=workers)
    with tempfile.TemporaryDirectory() as out:
        before = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
        start = time.perf_counter()
        result = import_bags([bag], out, config)
        wall = time.perf_counter() - start
        after = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = sum(a.ru_utime + a.ru_stime - b.ru_utime - b.ru_stime for a, b in zip(after, before))
    return result.written / wall, 1000 * cpu / result.written, result.written


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--ros", type=int, choices=(1, 2), default=2, help="write a ROS 1 or a ROS 2 bag")
    parser.add_argument("--threads", type=int, default=None, help="OpenCV/OpenMP/torch threads in this process")
    parser.add_argument("--smoke", action="store_true", help="tiny sizes, seconds: checks the script runs (CI)")
    args = parser.parse_args()
    if args.smoke:
        args.frames, args.workers = 3, [1]
    if args.threads is not None:
        import cv2

        os.environ["OMP_NUM_THREADS"] = str(args.threads)
        cv2.setNumThreads(args.threads)
        if "torch" in sys.modules:
            sys.modules["torch"].set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        bag = Path(tmp) / ("bench" if args.ros == 2 else "bench.bag")
        start = time.perf_counter()
        size = write_bag(bag, args.frames, ros2=args.ros == 2)
        print(f"wrote a ROS {args.ros} bag of {args.frames} frames (480x640 rgb8 + 16UC1 + camera_info), "
              f"{size / 2**20:.0f} MiB, in {time.perf_counter() - start:.1f} s")
        rates = []
        for w in args.workers:
            fps, cpu_ms, frames = bench(bag, w)
            rates.append(fps)
            print(f"workers={w}: {frames} frames, {fps:.1f} frames/s wall; {cpu_ms:.1f} CPU ms/frame")
        if len(rates) > 1:
            print(f"speed-up {args.workers[-1]} vs {args.workers[0]} workers: {rates[-1] / rates[0]:.2f}x")


if __name__ == "__main__":
    main()
