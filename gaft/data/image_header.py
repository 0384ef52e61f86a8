"""Image headers without decoding the pixels: size, channels and whether the file ends as its format says.

Validating a set before any compute must find a truncated image among thousands in well under a
second per thousand; :func:`image_header` reads a few hundred bytes at the start and the end of a
PNG or JPEG file (other formats OpenCV reads are decoded in full, which is slower but rare).
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
PNG_CHANNELS = {0: 1, 2: 3, 3: 3, 4: 2, 6: 4}  # colour type → channels as decoded (a palette gives RGB)
JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
TAIL = 1024  # bytes at the end searched for the end marker (some writers pad after it)


class ImageHeaderError(ValueError):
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


def image_header(path: str | os.PathLike) -> ImageHeader:
    """Width, height and channels of the image at ``path``; raises :class:`ImageHeaderError` saying what is wrong.

    A PNG or JPEG is judged by its header and its end marker (a truncated file has none); any other
    file is decoded by OpenCV in full.
    """
    path = Path(path)
    size = path.stat().st_size
    if size == 0:
        raise ImageHeaderError("the file is empty")
    with open(path, "rb") as handle:
        start = handle.read(8)
        handle.seek(0)
        if start == PNG_SIGNATURE:
            header = _png(handle, size)
        elif start[:2] == b"\xff\xd8":
            header = _jpeg(handle, size)
        else:
            image = cv2.imdecode(np.fromfile(path, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
            if image is None:
                raise ImageHeaderError(f"not an image OpenCV can decode (it starts with {start!r})")
            header = ImageHeader("other", image.shape[1], image.shape[0], 1 if image.ndim == 2 else image.shape[2])
    if header.width == 0 or header.height == 0:
        raise ImageHeaderError(f"the header gives a size of {header.width}x{header.height}")
    if header.channels not in (1, 2, 3, 4):
        raise ImageHeaderError(f"the header gives {header.channels} channels, expected 1 to 4")
    return header
