"""Broken manifest lines and images for the reader tests: Latin-1 text, a PNG header claiming a huge size."""

from __future__ import annotations

import struct
import zlib

LATIN1 = "b\xe9b\xe9.png".encode("latin-1")  # "bébé.png" saved as Latin-1: not UTF-8


def png_header_only(width: int, height: int) -> bytes:
    """A PNG whose header claims ``width`` × ``height`` (8-bit RGB) and whose only pixels are a few bytes."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\x00" * 16)) + \
        chunk(b"IEND", b"")
