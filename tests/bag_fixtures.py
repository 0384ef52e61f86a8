"""Real ROS 1 and ROS 2 bags written with rosbags' own writers, and what was written into them.

:func:`record` writes a short RGB-D traversal (colour, depth and camera_info topics, optional extra topics)
in any of the encodings gaft imports, with header stamps that jitter and receive times that lag, and
returns the truth: the colour pixels, the depth in metres, the stamps, the camera.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

NS = 1_000_000_000
T0 = 1_700_000_000 * NS + 123_456_789  # a realistic epoch time with a non-round fraction
SIZE = (64, 48)  # width, height
K = (50.5, 0.0, 31.75, 0.0, 51.25, 23.5, 0.0, 0.0, 1.0)
QUANT_A = 100.0 * 101.0  # image_transport's compressedDepth defaults: depth_quantization 100, max depth 10 m
QUANT_B = 1.0 - QUANT_A / 10.0


def typestore(ros2: bool):
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)


def _header(ts, ns: int, frame_id: str = "camera_color_optical_frame"):
    Header, Time = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    stamp = Time(sec=ns // NS, nanosec=ns % NS)
    if "seq" in Header.__dataclass_fields__:
        return Header(seq=0, stamp=stamp, frame_id=frame_id)
    return Header(stamp=stamp, frame_id=frame_id)


def image(ts, ns: int, array: np.ndarray, encoding: str, pad: int = 0, bigendian: bool = False):
    """A sensor_msgs/Image of ``array`` (its bytes as given), rows padded by ``pad`` bytes."""
    height, width = array.shape[:2]
    if bigendian:
        array = array.astype(array.dtype.newbyteorder(">"))
    rows = np.ascontiguousarray(array).view(np.uint8).reshape(height, -1)
    if pad:
        rows = np.concatenate([rows, np.zeros((height, pad), np.uint8)], axis=1)
    Image = ts.types["sensor_msgs/msg/Image"]
    return Image(header=_header(ts, ns), height=height, width=width, encoding=encoding,
                 is_bigendian=int(bigendian), step=rows.shape[1], data=rows.ravel().copy())


def compressed(ts, ns: int, data: bytes, fmt: str):
    Compressed = ts.types["sensor_msgs/msg/CompressedImage"]
    return Compressed(header=_header(ts, ns), format=fmt, data=np.frombuffer(data, np.uint8).copy())


def camera_info(ts, ns: int, size=SIZE, k=K, d=(0.0,) * 5, model: str = "plumb_bob"):
    Info = ts.types["sensor_msgs/msg/CameraInfo"]
    Roi = ts.types["sensor_msgs/msg/RegionOfInterest"]
    names = Info.__dataclass_fields__
    upper = "K" in names
    p = np.zeros(12)
    p[[0, 2, 5, 6, 10]] = k[0], k[2], k[4], k[5], 1.0
    values = {"K" if upper else "k": np.array(k, np.float64), "D" if upper else "d": np.array(d, np.float64),
              "R" if upper else "r": np.eye(3).ravel(), "P" if upper else "p": p}
    return Info(header=_header(ts, ns), height=size[1], width=size[0], distortion_model=model, binning_x=0,
                binning_y=0, roi=Roi(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False), **values)


def compressed_depth(mm: np.ndarray | None = None, metres: np.ndarray | None = None, ros2: bool = True):
    """(data, format) of a compressedDepth message: 16UC1 millimetres, or 32FC1 quantised inverse depth."""
    suffix = " png" if ros2 else ""
    if mm is not None:
        ok, png = cv2.imencode(".png", mm.astype(np.uint16))
        return struct.pack("<iff", 0, 0.0, 0.0) + png.tobytes(), f"16UC1; compressedDepth{suffix}"
    with np.errstate(divide="ignore", invalid="ignore"):
        valid = np.isfinite(metres) & (metres > 0) & (metres < 10.0)
        values = np.where(valid, np.rint(QUANT_A / np.where(valid, metres, 1.0) + QUANT_B), 0)
    ok, png = cv2.imencode(".png", values.astype(np.uint16))
    return struct.pack("<iff", 0, QUANT_A, QUANT_B) + png.tobytes(), f"32FC1; compressedDepth{suffix}"


def inverse_depth_mm(metres: np.ndarray) -> np.ndarray:
    """What a 32FC1 compressedDepth image of ``metres`` decodes to, in mm (the transport's quantisation)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        valid = np.isfinite(metres) & (metres > 0) & (metres < 10.0)
        values = np.where(valid, np.rint(QUANT_A / np.where(valid, metres, 1.0) + QUANT_B), 0)
        decoded = np.where(values > 0, QUANT_A / (values - QUANT_B), 0.0)
    return np.rint(decoded * 1000.0)


@dataclass
class Recording:
    """What :func:`record` wrote."""

    path: Path
    rgb: list[np.ndarray]  # the colour image each message decodes to (RGB, or grey for mono8)
    depth_m: list[np.ndarray | None]  # metres, 0 invalid, before any quantisation; None where dropped
    rgb_stamps: list[int]
    depth_stamps: list[int | None]
    rgb_payloads: list[bytes] = field(default_factory=list)  # the compressed colour messages' bytes
    depth_mm: list[np.ndarray | None] = field(default_factory=list)  # what the depth messages decode to (uint16 mm)


def _colour_message(ts, ns, rgb, colour, ros2):
    if colour == "rgb8":
        return image(ts, ns, rgb, "rgb8", pad=4), rgb, b""
    if colour == "bgr8":
        return image(ts, ns, rgb[:, :, ::-1], "bgr8"), rgb, b""
    if colour == "rgba8":
        alpha = np.full(rgb.shape[:2] + (1,), 200, np.uint8)
        return image(ts, ns, np.concatenate([rgb, alpha], axis=2), "rgba8"), rgb, b""
    if colour == "bgra8":
        alpha = np.full(rgb.shape[:2] + (1,), 7, np.uint8)
        return image(ts, ns, np.concatenate([rgb[:, :, ::-1], alpha], axis=2), "bgra8", pad=2), rgb, b""
    if colour == "mono8":
        grey = rgb[:, :, 0].copy()
        return image(ts, ns, grey, "mono8", pad=3), grey, b""
    if colour == "bayer_rggb8":
        return image(ts, ns, rgb[:, :, 0].copy(), "bayer_rggb8"), rgb, b""
    if colour in ("jpeg", "png"):
        ok, data = cv2.imencode(".jpg" if colour == "jpeg" else ".png", rgb[:, :, ::-1])
        data = data.tobytes()
        fmt = f"rgb8; {colour} compressed bgr8"
        decoded = cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        return compressed(ts, ns, data, fmt), decoded, data
    raise ValueError(colour)


def _depth_message(ts, ns, metres, depth, ros2):
    mm = np.rint(metres * 1000.0)
    if depth == "16UC1":
        return image(ts, ns, mm.astype(np.uint16), "16UC1"), mm
    if depth == "mono8":
        return image(ts, ns, np.clip(mm / 40, 0, 255).astype(np.uint8), "mono8"), mm
    if depth == "16UC1_be":
        return image(ts, ns, mm.astype(np.uint16), "16UC1", bigendian=True), mm
    if depth == "32FC1":
        f = np.where(metres > 0, metres, np.nan).astype(np.float32)
        return image(ts, ns, f, "32FC1", pad=8), np.rint(f.astype(np.float64) * 1000.0)
    if depth == "compressedDepth":
        data, fmt = compressed_depth(mm=mm, ros2=ros2)
        return compressed(ts, ns, data, fmt), mm
    if depth == "compressedDepth32":
        data, fmt = compressed_depth(metres=metres, ros2=ros2)
        return compressed(ts, ns, data, fmt), inverse_depth_mm(metres)
    raise ValueError(depth)


def open_writer(path: Path, ros2: bool, storage: str = "sqlite3", compression: str | None = None):
    """A rosbags writer (not opened) for a ROS 1 .bag file or a ROS 2 folder, with optional compression."""
    if not ros2:
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
        if compression:
            writer.set_compression(getattr(Writer.CompressionFormat, compression.upper()))
        return writer
    from rosbags import rosbag2
    from rosbags.rosbag2 import Writer

    plugins = getattr(rosbag2, "StoragePlugin", None) or Writer.StoragePlugin
    kwargs = {"storage_plugin": getattr(plugins, storage.upper())}
    try:
        writer = Writer(path, version=8, **kwargs)
    except TypeError:
        writer = Writer(path, **kwargs)
    if compression:
        mode = getattr(rosbag2, "CompressionMode", None) or Writer.CompressionMode
        fmt = getattr(rosbag2, "CompressionFormat", None) or Writer.CompressionFormat
        writer.set_compression(getattr(mode, compression.upper()), fmt.ZSTD)
    return writer


def write_messages(path: Path, ros2: bool, messages: list[tuple[str, int, object]], storage: str = "sqlite3",
                   compression: str | None = None) -> Path:
    """Write ``(topic, receive ns, message)`` in receive order; each topic's type is its message's."""
    ts = typestore(ros2)
    writer = open_writer(path, ros2, storage, compression)
    with writer:
        connections = {}
        for topic, _, msg in messages:
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msg.__msgtype__, typestore=ts)
        for topic, ns, msg in sorted(messages, key=lambda m: m[1]):
            raw = ts.serialize_cdr(msg, msg.__msgtype__) if ros2 else ts.serialize_ros1(msg, msg.__msgtype__)
            writer.write(connections[topic], ns, raw)
    return path


def scene(rng: np.random.Generator, size=SIZE) -> tuple[np.ndarray, np.ndarray]:
    """A random colour image and a depth map in metres (0.3-8 m, about 5 % invalid)."""
    width, height = size
    rgb = rng.integers(0, 256, size=(height, width, 3), dtype=np.uint8)
    metres = rng.uniform(0.3, 8.0, size=(height, width))
    metres[rng.random((height, width)) < 0.05] = 0.0
    return rgb, metres


def ground_depth(size=SIZE, k=K, height: float = 0.5, pitch_deg: float = 25.0) -> np.ndarray:
    """Depth in metres of flat ground seen by a camera ``height`` above it, pitched down; 0 above the horizon."""
    width, h = size
    theta = np.deg2rad(pitch_deg)
    v = (np.arange(h, dtype=np.float64)[:, None] - k[5]) / k[4]
    across = np.cos(theta) * v + np.sin(theta)  # [h, 1] down-component of each row's ray (z = 1)
    metres = np.where(across > 1e-3, height / np.maximum(across, 1e-3), 0.0)
    metres = np.broadcast_to(metres, (h, width)).copy()
    metres[metres > 8.0] = 0.0
    return metres


def record(path: Path, ros2: bool, colour: str = "rgb8", depth: str = "16UC1", frames: int = 6,
           storage: str = "sqlite3", compression: str | None = None, period_ms: float = 100.0,
           jitter_ms: float = 4.0, drop_depth: tuple[int, ...] = (), extra: list | None = None,
           info: dict | None = None, seed: int = 0, size=SIZE, depth_size=None, zero_stamps: bool = False,
           corrupt: tuple[int, ...] = (), ground: bool = False) -> Recording:
    """A traversal of ``frames`` colour + depth messages at 1 / period, camera_info with each colour image.

    Header stamps jitter by up to ``jitter_ms``; the bag receives each message 20-40 ms after its stamp.
    Depth messages listed in ``drop_depth`` are left out (their colour image then has no partner).
    ``info`` overrides camera_info arguments (size, k, d, model); ``extra`` adds (topic, ns, msg) items.
    ``depth_size`` gives depth another size than colour; ``zero_stamps`` publishes header stamps of 0;
    compressed colour messages listed in ``corrupt`` are cut short; ``ground`` gives every frame the depth of
    flat ground (:func:`ground_depth`), on which the geometric prior succeeds.
    """
    rng = np.random.default_rng(seed)
    ts = typestore(ros2)
    messages = list(extra or [])
    rec = Recording(path, [], [], [], [])
    for i in range(frames):
        base = T0 + int(i * period_ms * 1e6)
        t_rgb = base + int(rng.uniform(-jitter_ms, jitter_ms) * 1e6)
        t_depth = base + int(rng.uniform(-jitter_ms, jitter_ms) * 1e6)
        rgb, metres = scene(rng, size)
        if depth_size is not None:
            metres = scene(rng, depth_size)[1]
        if ground:
            metres = ground_depth(depth_size or size)
        stamp_rgb, stamp_depth = (0, 0) if zero_stamps else (t_rgb, t_depth)
        msg, truth, payload = _colour_message(ts, stamp_rgb, rgb, colour, ros2)
        if i in corrupt:
            msg.data = msg.data[: msg.data.size // 3].copy()
        messages.append(("/camera/color/image_raw", t_rgb + int(rng.uniform(20, 40) * 1e6), msg))
        messages.append(("/camera/color/camera_info", t_rgb + int(rng.uniform(20, 40) * 1e6),
                         camera_info(ts, stamp_rgb, **(info or {}))))
        rec.rgb.append(truth)
        rec.rgb_stamps.append(t_rgb)
        rec.rgb_payloads.append(payload)
        if i in drop_depth:
            rec.depth_m.append(None)
            rec.depth_mm.append(None)
            rec.depth_stamps.append(None)
            continue
        msg, mm = _depth_message(ts, stamp_depth, metres, depth, ros2)
        messages.append(("/camera/depth/image_rect_raw", t_depth + int(rng.uniform(20, 40) * 1e6), msg))
        rec.depth_m.append(metres)
        rec.depth_mm.append(np.nan_to_num(mm, nan=0.0).astype(np.uint16))
        rec.depth_stamps.append(t_depth)
    write_messages(path, ros2, messages, storage, compression)
    return rec


TOPICS = ["--rgb_topic", "/camera/color/image_raw", "--depth_topic", "/camera/depth/image_rect_raw",
          "--camera_info_topic", "/camera/color/camera_info"]
