"""Frames of ``gaft detect`` straight from a robot log: one image topic of a ROS 1 or ROS 2 bag.

The bag is opened with gaft's bag readers (:mod:`gaft.data.bags.reader`: ``rosbags``' ``AnyReader``, the
typestore of the bag's own definitions) and the topic checked before the first frame: it must exist, carry
``sensor_msgs/Image`` or ``sensor_msgs/CompressedImage`` and hold messages. Messages become frames in the
order the bag stores them, decoded by :func:`gaft.data.bags.images.decode_colour` (``rgb8``, ``bgr8``,
``rgba8``, ``bgra8``, ``mono8``, JPEG or PNG); a frame's ``timestamp`` is its header stamp in seconds
(the receive time where the publisher leaves the stamp at 0), ``stamp_ns`` the same in nanoseconds, its
name ``<bag>_<message index>`` as in ``gaft data hazard-set``.

A message that cannot be a frame — one that does not deserialise, an unsupported encoding, raw data shorter
than its size says, a JPEG or PNG cut short (no end marker) or over the pixel limit — is an unreadable frame
naming the bag, the topic and the message, never the end of the run.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from gaft.data.bags.errors import BagError, where
from gaft.data.bags.images import IMAGE_TYPES, EncodingError, colour_problem, compressed_kind, decode_colour, image_data
from gaft.data.bags.reader import Message, deserialize, header_ns, open_bag, resolve_bag, topic_connections, walk
from gaft.data.image_header import MAX_PIXELS, ImageHeader, ImageHeaderError, check_header, peek_bytes
from gaft.deploy.frames import Frame, FrameSource


class BagFrames(FrameSource):
    """The frames of one image topic of a bag (see the module docstring)."""

    kind = "bag"

    def __init__(self, path: str | Path, topic: str, max_pixels: int | None = MAX_PIXELS) -> None:
        self.source = resolve_bag(path)
        self.name, self.topic, self.max_pixels = self.source.name, topic, max_pixels
        with open_bag(self.source) as reader:  # checked here; read by the reading thread, which opens its own
            connections = topic_connections(reader, self.source, topic, IMAGE_TYPES, "--topic")
            self.total = int(reader.topics[topic].msgcount)
            span = (int(reader.end_time) - int(reader.start_time)) / 1e9
        self.types = sorted({c.msgtype.rsplit("/", 1)[-1] for c in connections})
        self.fps = (self.total - 1) / span if self.total > 1 and span > 0 else None

    def describe(self) -> str:
        rate = f", about {self.fps:.1f} fps" if self.fps else ""
        return f"bag {self.source} topic {self.topic} ({self.total} {'/'.join(self.types)} messages{rate})"

    def __iter__(self) -> Iterator[Frame]:
        with open_bag(self.source) as reader:
            connections = list(reader.topics[self.topic].connections)
            for i, message in enumerate(walk(reader, self.source, connections)):
                yield self._frame(reader, i, message)

    def _frame(self, reader: object, i: int, message: Message) -> Frame:
        at = where(self.source, message.topic, message.index, message.bag_ns)
        name = f"{self.name}_{message.index:06d}"
        stamp = message.bag_ns
        try:
            msg = deserialize(reader, self.source, message)
            stamp = header_ns(msg) or message.bag_ns  # a stamp of 0: the publisher does not stamp its images
            rgb = self._decode(image_data(msg, message.msgtype))
        except BagError as err:
            return Frame(index=i, name=name, rgb=None, timestamp=stamp / 1e9, stamp_ns=stamp, error=str(err))
        except (EncodingError, ImageHeaderError) as err:
            return Frame(index=i, name=name, rgb=None, timestamp=stamp / 1e9, stamp_ns=stamp, error=f"{at}: {err}")
        return Frame(index=i, name=name, rgb=rgb, timestamp=stamp / 1e9, stamp_ns=stamp)

    def _decode(self, image) -> np.ndarray:
        """RGB uint8 [H, W, 3] of an image message; raises EncodingError or ImageHeaderError saying why not."""
        problem = colour_problem(image)
        if problem:
            raise EncodingError(problem)
        if image.compressed:
            if compressed_kind(image) in ("jpeg", "png"):
                peek_bytes(image.data, self.max_pixels)  # truncated or oversized: refused before decoding
        else:
            check_header(ImageHeader("raw", image.width, image.height, 3), self.max_pixels)
        rgb = decode_colour(image)
        return cv2.cvtColor(rgb, cv2.COLOR_GRAY2RGB) if rgb.ndim == 2 else rgb
