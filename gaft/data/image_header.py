"""Image headers without decoding the pixels: size, channels and whether the file ends as its format says.

Validating a set before any compute must find a truncated image among thousands in well under a
second per thousand; :func:`image_header` reads a few hundred bytes at the start and the end of a
PNG or JPEG file (other formats OpenCV reads are decoded in full, which is slower but rare).

A header claiming more than :data:`MAX_PIXELS` pixels is refused before anything is decoded: a 0.7 MB
PNG of 15000x15000 pixels would otherwise decode to 0.7 GB (1.7 GB at the decoder's peak). The same
checks run on encoded bytes in memory (:func:`peek_bytes`, e.g. a bag's CompressedImage).
"""

from __future__ import annotations

import io
import os
import struct
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from gaft.errors import UserError

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
PNG_CHANNELS = {0: 1, 2: 3, 3: 3, 4: 2, 6: 4}  # colour type → channels as decoded (a palette gives RGB)
JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
TAIL = 1024  # bytes at the end searched for the end marker (some writers pad after it)
MAX_PIXELS = 1 << 26  # 67 megapixels (8192 x 8192): far above any camera gaft reads, far below a decode bomb


class ImageHeaderError(UserError, ValueError):
    """The file is not an image of its format, or ends before its end marker; the message says which."""


@dataclass(frozen=True)
class ImageHeader:
    format: str  # "png", "jpeg" or "other" (decoded in full)
    width: int
    height: int
    channels: int


def _png(handle, size: int) -> ImageHeader:
    head = handle.read(33)
    if len(head) < 33 or head[12:16] != b"IHDR":
        raise ImageHeaderError("the PNG header chunk (IHDR) is missing")
    width, height, bit_depth, colour = struct.unpack(">IIBB", head[16:26])
    if colour not in PNG_CHANNELS:
        raise ImageHeaderError(f"PNG colour type {colour} is not one of {sorted(PNG_CHANNELS)}")
    handle.seek(max(0, size - TAIL))
    if b"IEND" not in handle.read(TAIL):
        raise ImageHeaderError("the file ends before the PNG end chunk (IEND): truncated")
    return ImageHeader("png", width, height, PNG_CHANNELS[colour])


def _jpeg(handle, size: int) -> ImageHeader:
    handle.seek(2)
    found = None
    while found is None:
        byte = handle.read(1)
        while byte == b"\xff":  # fill bytes before a marker
            byte = handle.read(1)
        if not byte:
            raise ImageHeaderError("the file ends before the JPEG frame header (SOF): truncated")
        marker = byte[0]
        if marker in (0x01, *range(0xD0, 0xD8)):  # markers without a length
            continue
        if marker == 0xDA:
            raise ImageHeaderError("the JPEG scan starts before a frame header (SOF)")
        length = handle.read(2)
        if len(length) < 2:
            raise ImageHeaderError("the file ends inside a JPEG segment header: truncated")
        (length,) = struct.unpack(">H", length)
        if marker in JPEG_SOF:
            body = handle.read(6)
            if len(body) < 6:
                raise ImageHeaderError("the file ends inside the JPEG frame header: truncated")
            _, height, width, channels = struct.unpack(">BHHB", body)
            found = ImageHeader("jpeg", width, height, channels)
        else:
            handle.seek(length - 2, os.SEEK_CUR)
    handle.seek(max(0, size - TAIL))
    if b"\xff\xd9" not in handle.read(TAIL):
        raise ImageHeaderError("the file ends before the JPEG end marker (FFD9): truncated")
    return found


def _peek(handle, size: int) -> ImageHeader | None:
    """The header of a PNG or JPEG at ``handle`` (``size`` bytes long), or None for another format."""
    start = handle.read(8)
    handle.seek(0)
    if start == PNG_SIGNATURE:
        return _png(handle, size)
    if start[:2] == b"\xff\xd8":
        return _jpeg(handle, size)
    return None


def check_header(header: ImageHeader, max_pixels: int | None = MAX_PIXELS) -> ImageHeader:
    """``header`` when its size, channels and pixel count are plausible; else :class:`ImageHeaderError`."""
    if header.width == 0 or header.height == 0:
        raise ImageHeaderError(f"the header gives a size of {header.width}x{header.height}")
    if header.channels not in (1, 2, 3, 4):
        raise ImageHeaderError(f"the header gives {header.channels} channels, expected 1 to 4")
    if max_pixels is not None and header.width * header.height > max_pixels:
        raise ImageHeaderError(f"the header gives {header.width}x{header.height} = "
                               f"{header.width * header.height / 1e6:.0f} megapixels, over the limit of "
                               f"{max_pixels / 1e6:.0f} megapixels for a decoded image")
    return header


def peek_header(path: str | os.PathLike, max_pixels: int | None = MAX_PIXELS) -> ImageHeader | None:
    """The checked header of a PNG or JPEG file without decoding it; None for any other format.

    Raises :class:`ImageHeaderError` for an empty, truncated or implausible file (see :func:`check_header`).
    """
    size = os.stat(path).st_size
    if size == 0:
        raise ImageHeaderError("the file is empty")
    with open(path, "rb") as handle:
        header = _peek(handle, size)
    return None if header is None else check_header(header, max_pixels)


def peek_bytes(data: bytes | np.ndarray, max_pixels: int | None = MAX_PIXELS) -> ImageHeader | None:
    """:func:`peek_header` of encoded image bytes in memory (a PNG or JPEG message); None for other formats."""
    raw = data.tobytes() if isinstance(data, np.ndarray) else bytes(data)
    if not raw:
        raise ImageHeaderError("the data are empty")
    header = _peek(io.BytesIO(raw), len(raw))
    return None if header is None else check_header(header, max_pixels)


def image_header(path: str | os.PathLike, max_pixels: int | None = MAX_PIXELS) -> ImageHeader:
    """Width, height and channels of the image at ``path``; raises :class:`ImageHeaderError` saying what is wrong.

    A PNG or JPEG is judged by its header and its end marker (a truncated file has none) and refused when it
    claims more than ``max_pixels`` pixels; any other file is decoded by OpenCV in full.
    """
    path = Path(path)
    header = peek_header(path, max_pixels)
    if header is not None:
        return header
    image = cv2.imdecode(np.fromfile(path, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        with open(path, "rb") as handle:
            start = handle.read(8)
        raise ImageHeaderError(f"not an image OpenCV can decode (it starts with {start!r})")
    channels = 1 if image.ndim == 2 else image.shape[2]
    return check_header(ImageHeader("other", image.shape[1], image.shape[0], channels), max_pixels)
