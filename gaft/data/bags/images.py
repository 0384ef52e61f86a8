"""``sensor_msgs/Image`` and ``sensor_msgs/CompressedImage`` messages → NumPy images, and back to files.

Colour: ``rgb8``, ``bgr8``, ``rgba8``, ``bgra8``, ``mono8`` raw images and JPEG/PNG compressed images become
RGB uint8 [H, W, 3] (grey [H, W] for ``mono8`` and grey JPEGs; alpha is dropped). Depth: ``16UC1``/``mono16``
(millimetres), ``32FC1`` (metres) and ``compressedDepth`` PNG (the image_transport plugin: a 12-byte header
``int32 format, float32 depthQuantA, depthQuantB`` then a PNG of millimetres, or of quantised inverse depth
for 32FC1) become uint16 millimetres [H, W], 0 where invalid (NaN, ±inf, ≤ 0 or beyond 65.535 m).

The bag's messages are deserialised by rosbags' typestore; :func:`image_data` keeps the fields decoding
needs in a small picklable record, so that decoding and encoding can run in worker processes. Decoding
problems raise :class:`EncodingError` without bag context; the caller adds the bag, topic and message.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from gaft.errors import UserError

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
IMAGE_TYPES = (IMAGE, COMPRESSED_IMAGE)

COLOUR_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8")
DEPTH_ENCODINGS = ("16UC1", "mono16", "32FC1")
_CHANNELS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "16UC1": 1, "mono16": 1, "32FC1": 1}
_BYTES = {"16UC1": 2, "mono16": 2, "32FC1": 4}

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
JPEG_MAGIC = b"\xff\xd8\xff"
COMPRESSED_DEPTH_HEADER = 12  # int32 compression format, float32 depthQuantA, float32 depthQuantB
MAX_DEPTH_MM = 65535

PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 1]  # fast; the files are lossless at every level


class EncodingError(UserError, ValueError):
    """An image message that cannot be decoded as the kind of image its topic should carry."""


@dataclass(frozen=True)
class ImageData:
    """What decoding needs of one image message (picklable, so it can go to a worker process).

    ``encoding`` is ``Image.encoding`` or ``CompressedImage.format``; width, height and step are 0 for a
    compressed image, whose size is known only once decoded.
    """

    compressed: bool
    encoding: str
    width: int
    height: int
    step: int
    bigendian: bool
    data: np.ndarray  # uint8 [bytes]

    @property
    def size(self) -> tuple[int, int] | None:
        """(width, height) of a raw image; None for a compressed one."""
        return None if self.compressed else (self.width, self.height)


def image_data(msg: object, msgtype: str) -> ImageData:
    """The decoding fields of a deserialised ``Image`` or ``CompressedImage`` message."""
    data = np.asarray(msg.data, dtype=np.uint8)
    if msgtype == COMPRESSED_IMAGE:
        return ImageData(True, str(msg.format), 0, 0, 0, False, data)
    return ImageData(False, str(msg.encoding), int(msg.width), int(msg.height), int(msg.step),
                     bool(msg.is_bigendian), data)


# checks on the message fields (no pixels decoded) ---------------------------------------------------


def colour_problem(image: ImageData) -> str | None:
    """Why ``image`` cannot be a colour image, or None; from its encoding, format and size (no pixel data)."""
    if image.compressed:
        kind = compressed_kind(image)
        if kind in ("jpeg", "png"):
            return None
        return (f"CompressedImage format {image.encoding!r} is not JPEG or PNG (supported for colour: a "
                "'jpeg' or 'png' CompressedImage)")
    if image.encoding not in COLOUR_ENCODINGS:
        return (f"encoding {image.encoding!r} is not supported for colour (supported: "
                f"{', '.join(COLOUR_ENCODINGS)}, or a JPEG/PNG CompressedImage)")
    return _raw_shape_problem(image)


def depth_problem(image: ImageData) -> str | None:
    """Why ``image`` cannot be a depth image, or None; from its encoding, format and size (no pixel data)."""
    if image.compressed:
        fmt = image.encoding.lower()
        if "compresseddepth" in fmt:
            if "rvl" in fmt:
                return (f"CompressedImage format {image.encoding!r}: compressedDepth RVL is not supported "
                        "(supported: compressedDepth PNG)")
            if not (fmt.startswith("16uc1") or fmt.startswith("32fc1") or fmt.startswith("mono16")):
                return f"CompressedImage format {image.encoding!r}: expected a 16UC1 or 32FC1 compressedDepth image"
            return None
        if compressed_kind(image) == "png":
            return None  # a plain 16-bit PNG: checked once decoded
        return (f"CompressedImage format {image.encoding!r} is not depth (supported: compressedDepth PNG, or a "
                "16-bit PNG)")
    if image.encoding not in DEPTH_ENCODINGS:
        hint = " (8-bit images are visualisations, not depth)" if image.encoding in COLOUR_ENCODINGS else ""
        return (f"encoding {image.encoding!r} is not supported for depth{hint} (supported: 16UC1 and mono16 in "
                "millimetres, 32FC1 in metres, or a compressedDepth CompressedImage)")
    return _raw_shape_problem(image)


def _raw_shape_problem(image: ImageData) -> str | None:
    """An empty size: the topic cannot carry images. Short data is one corrupt message (:func:`_raw_size_problem`),
    found when it is decoded, so that the import counts it instead of refusing the bag."""
    if image.width <= 0 or image.height <= 0:
        return f"image size {image.width}x{image.height} is empty"
    return None


def _raw_size_problem(image: ImageData) -> str | None:
    row = image.width * _CHANNELS[image.encoding] * _BYTES.get(image.encoding, 1)
    if image.width <= 0 or image.height <= 0:
        return f"image size {image.width}x{image.height} is empty"
    if image.step < row:
        return f"step {image.step} is shorter than a row of {image.width} {image.encoding} pixels ({row} bytes)"
    if image.data.size < image.step * (image.height - 1) + row:
        return (f"data has {image.data.size} bytes, a {image.width}x{image.height} {image.encoding} image with "
                f"step {image.step} needs {image.step * image.height}")
    return None


def compressed_kind(image: ImageData) -> str:
    """``"jpeg"``, ``"png"``, ``"compressedDepth"`` or ``"unknown"``, from the format and the data's magic bytes."""
    fmt = image.encoding.lower()
    if "compresseddepth" in fmt:
        return "compressedDepth"
    head = image.data[:8].tobytes()
    if head.startswith(JPEG_MAGIC):
        return "jpeg"
    if head.startswith(PNG_MAGIC):
        return "png"
    if "jpeg" in fmt or "jpg" in fmt:
        return "jpeg"
    if "png" in fmt:
        return "png"
    return "unknown"


# decoding --------------------------------------------------------------------------------------------


def _raw_array(image: ImageData) -> np.ndarray:
    """[H, W, C] (or [H, W]) view of a raw image's pixels, honouring step and byte order."""
    problem = _raw_size_problem(image)
    if problem:
        raise EncodingError(problem)
    channels = _CHANNELS[image.encoding]
    width_bytes = _BYTES.get(image.encoding, 1)
    rows = image.data[: image.step * image.height]
    if rows.size < image.step * image.height:  # the last row may lack its padding
        rows = np.concatenate([rows, np.zeros(image.step * image.height - rows.size, np.uint8)])
    rows = rows.reshape(image.height, image.step)[:, : image.width * channels * width_bytes]
    if width_bytes == 1:
        pixels = rows
    else:
        dtype = {"16UC1": "u2", "mono16": "u2", "32FC1": "f4"}[image.encoding]
        pixels = np.ascontiguousarray(rows).view((">" if image.bigendian else "<") + dtype)
    shape = (image.height, image.width) if channels == 1 else (image.height, image.width, channels)
    return pixels.reshape(shape)


def _imdecode(data: np.ndarray, what: str) -> np.ndarray:
    decoded = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if decoded is None:
        raise EncodingError(f"{what}: the data ({data.size} bytes) cannot be decoded (corrupt or truncated?)")
    return decoded


def decode_colour(image: ImageData) -> np.ndarray:
    """RGB uint8 [H, W, 3], or grey [H, W] for mono images."""
    problem = colour_problem(image)
    if problem:
        raise EncodingError(problem)
    if image.compressed:
        decoded = _imdecode(image.data, f"CompressedImage ({image.encoding})")
        if decoded.dtype != np.uint8:
            raise EncodingError(f"CompressedImage ({image.encoding}) decodes to {decoded.dtype}, expected an "
                                "8-bit colour image")
        if decoded.ndim == 2:
            return decoded
        code = cv2.COLOR_BGRA2RGB if decoded.shape[2] == 4 else cv2.COLOR_BGR2RGB  # OpenCV decodes to BGR
        return cv2.cvtColor(decoded, code)
    pixels = _raw_array(image)
    if image.encoding == "mono8":
        return np.ascontiguousarray(pixels)
    if image.encoding == "rgb8":
        return np.ascontiguousarray(pixels)
    if image.encoding == "rgba8":
        return np.ascontiguousarray(pixels[:, :, :3])
    code = cv2.COLOR_BGR2RGB if image.encoding == "bgr8" else cv2.COLOR_BGRA2RGB
    return cv2.cvtColor(np.ascontiguousarray(pixels), code)


def metres_to_mm(depth: np.ndarray) -> np.ndarray:
    """uint16 millimetres of a float depth map in metres (nearest mm); NaN, ±inf, ≤ 0 and > 65.535 m → 0."""
    depth = np.asarray(depth, dtype=np.float64)
    with np.errstate(invalid="ignore", over="ignore"):
        mm = np.rint(depth * 1000.0)
        valid = np.isfinite(mm) & (mm > 0) & (mm <= MAX_DEPTH_MM)
    return np.where(valid, mm, 0).astype(np.uint16)


def _compressed_depth(image: ImageData) -> np.ndarray:
    data = image.data
    fmt = image.encoding.lower()
    what = f"compressedDepth image ({image.encoding})"
    if data[:8].tobytes() == PNG_MAGIC:  # an old publisher without the configuration header
        header, png = None, data
    else:
        if data.size <= COMPRESSED_DEPTH_HEADER:
            raise EncodingError(f"{what}: {data.size} bytes, too short for the 12-byte header and a PNG")
        header, png = data[:COMPRESSED_DEPTH_HEADER], data[COMPRESSED_DEPTH_HEADER:]
        if png[:8].tobytes() != PNG_MAGIC:
            raise EncodingError(f"{what}: no PNG after the 12-byte header (RVL or another codec is not supported)")
    values = _imdecode(png, what)
    if values.dtype != np.uint16 or values.ndim != 2:
        raise EncodingError(f"{what}: the PNG is {values.dtype} with shape {values.shape}, expected 16-bit grey")
    if not fmt.startswith("32fc1"):
        return values  # 16UC1: millimetres
    if header is None:
        raise EncodingError(f"{what}: a 32FC1 compressedDepth image needs the header with its quantisation")
    quant_a, quant_b = (float(v) for v in header[4:12].view("<f4"))
    # inverse-depth quantisation of image_transport: value = depthQuantA / depth + depthQuantB, 0 = invalid
    v = values.astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        metres = np.where(values > 0, quant_a / (v - quant_b), np.nan)
    return metres_to_mm(metres)


def decode_depth_mm(image: ImageData) -> np.ndarray:
    """Depth in millimetres, uint16 [H, W], 0 where invalid."""
    problem = depth_problem(image)
    if problem:
        raise EncodingError(problem)
    if image.compressed:
        if compressed_kind(image) == "compressedDepth":
            return _compressed_depth(image)
        values = _imdecode(image.data, f"CompressedImage ({image.encoding})")
        if values.dtype != np.uint16 or values.ndim != 2:
            raise EncodingError(f"CompressedImage ({image.encoding}) decodes to {values.dtype} with shape "
                                f"{values.shape}, expected a 16-bit grey PNG of millimetres")
        return values
    pixels = _raw_array(image)
    if image.encoding == "32FC1":
        return metres_to_mm(pixels)
    return np.ascontiguousarray(pixels, dtype=np.uint16)


# encoding --------------------------------------------------------------------------------------------


def encode_colour(rgb: np.ndarray, fmt: str, jpeg_quality: int = 95) -> bytes:
    """PNG or JPEG bytes of an RGB [H, W, 3] (or grey [H, W]) uint8 image."""
    bgr = rgb if rgb.ndim == 2 else cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    if fmt == "png":
        ok, buffer = cv2.imencode(".png", bgr, PNG_PARAMS)
    elif fmt == "jpeg":
        ok, buffer = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    else:
        raise ValueError(f"image format must be 'png' or 'jpeg', got {fmt!r}")
    if not ok:
        raise EncodingError(f"OpenCV could not encode a {rgb.shape} image as {fmt}")
    return buffer.tobytes()


def encode_depth(mm: np.ndarray) -> bytes:
    """16-bit PNG bytes of a uint16 millimetre depth map."""
    ok, buffer = cv2.imencode(".png", np.ascontiguousarray(mm, dtype=np.uint16), PNG_PARAMS)
    if not ok:
        raise EncodingError(f"OpenCV could not encode a {mm.shape} depth map as PNG")
    return buffer.tobytes()
