"""What every ``gaft detect`` source yields: :class:`Frame` records, from a :class:`FrameSource` (the readers'
base). Readers live in :mod:`gaft.deploy.sources` (files, videos, cameras) and :mod:`gaft.deploy.bag_source`.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Frame:
    """One frame of the input, readable or not."""

    index: int  # position in the input, 0-based (unreadable frames count)
    name: str  # file path (relative to the folder or manifest), or "frame N" for a video or camera
    rgb: np.ndarray | None  # uint8 [H, W, 3], None when unreadable
    timestamp: float | None = None  # seconds, when the source knows it
    sequence: str = ""  # manifest sequence
    label: int | None = None  # manifest label (hazard sets)
    scenario: str = ""
    error: str | None = None  # why the frame could not be read
    stamp_ns: int | None = None  # the exact stamp in nanoseconds (bags)



class FrameSource:
    """Base of the readers: ``kind``, ``describe()``, ``total`` (frames, when known) and iteration.

    A reader of files also has ``readers()``: one callable per frame that reads it, so that frames can be
    decoded in parallel (OpenCV decodes without the GIL) and handed on in input order.
    """

    kind = "source"
    total: int | None = None
    fps: float | None = None  # frames per second, when the source knows it (videos, cameras)
    has_labels = False  # manifests of hazard sets
    has_sequences = False

    def __iter__(self) -> Iterator[Frame]:
        raise NotImplementedError

    def describe(self) -> str:
        raise NotImplementedError

    def close(self) -> None:
        """Release the device or file (idempotent)."""
