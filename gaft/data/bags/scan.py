"""The two walks through a bag: a scan of timestamps, sizes, encodings and the camera, then the selected images.

The scan deserialises every message of the image and camera_info topics once, keeps only their times
and what the checks need, and stops at the first message that cannot be used (unsupported encoding,
image size or camera changing mid-bag), naming it. The second walk goes over the same connections, so
every message has the same index in its topic, and deserialises only the messages that were selected.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field

import numpy as np

from gaft.data.bags.camera_info import CAMERA_INFO, CameraModel, camera_model, undistorted
from gaft.data.bags.errors import BagError, where
from gaft.data.bags.images import (
    IMAGE_TYPES,
    EncodingError,
    ImageData,
    colour_problem,
    compressed_kind,
    decode_colour,
    decode_depth_mm,
    depth_problem,
    image_data,
)
from gaft.data.bags.reader import BagSource, deserialize, header_ns, topic_connections, walk
from gaft.data.bags.sync import stamp_text

COLOUR, DEPTH = "colour", "depth"


@dataclass(frozen=True)
class TopicRequest:
    """A topic to read, its role and the option that named it (for messages)."""

    topic: str
    role: str  # "colour", "depth" or "camera_info"
    option: str


@dataclass
class ImageStream:
    """Times and checked properties of every message of one image topic, in bag order."""

    topic: str
    role: str
    index: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # [N] message index in the topic
    stamp: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # [N] ns, header or bag time
    bag_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # [N] ns the bag recorded it
    size: tuple[int, int] | None = None  # (width, height)
    kind: str = "raw"  # "raw", or the compressed kind: "jpeg", "png", "compressedDepth"

    def __len__(self) -> int:
        return int(self.index.size)


@dataclass
class BagScan:
    """What a scan found: the image streams, the camera, and the topics walked (in the order walked)."""

    source: BagSource
    topics: list[str]
    streams: dict[str, ImageStream]
    camera: CameraModel | None = None
    camera_topic: str | None = None
    camera_info_messages: int = 0


def scan_bag(reader: object, source: BagSource, colour: TopicRequest, depth: TopicRequest | None = None,
             camera_info: TopicRequest | None = None, stamp: str = "header") -> BagScan:
    """Walk the requested topics once: times, sizes and encodings of the images, and the one camera.

    ``stamp`` is ``"header"`` (the sensor's ``header.stamp``) or ``"bag"`` (the time the bag recorded the
    message). Raises :class:`BagError` naming the first message that cannot be used.
    """
    requests = [r for r in (colour, depth, camera_info) if r is not None]
    topics = [r.topic for r in requests]
    if len(set(topics)) != len(topics):
        named = ", ".join(f"{r.option} {r.topic}" for r in requests)
        raise BagError(f"bag {source}: the topics must differ, got {named}")
    for request in requests:
        accepted = (CAMERA_INFO,) if request.role == "camera_info" else IMAGE_TYPES
        topic_connections(reader, source, request.topic, accepted, request.option)
    images = {r.topic: r for r in requests if r.role != "camera_info"}
    columns: dict[str, list[list[int]]] = {t: [[], [], []] for t in images}
    streams = {t: ImageStream(t, r.role) for t, r in images.items()}
    scan = BagScan(source, topics, streams)
    first: dict[str, tuple[int, int, tuple[int, int] | None]] = {}
    camera_at: tuple[int, int] | None = None
    for message in walk(reader, source, _connections(reader, topics)):
        msg = deserialize(reader, source, message)
        at = where(source, message.topic, message.index, message.bag_ns)
        if camera_info is not None and message.topic == camera_info.topic:
            model = camera_model(msg)
            scan.camera_info_messages += 1
            if scan.camera is None:
                scan.camera, scan.camera_topic, camera_at = model, message.topic, (message.index, message.bag_ns)
            else:
                changes = scan.camera.differences(model)
                if changes:
                    raise BagError(f"{at}: the camera changes mid-bag ({'; '.join(changes)}; the first camera_info "
                                   f"was message {camera_at[0]} at t = {stamp_text(camera_at[1])} s); gaft needs one "
                                   "camera per bag: split the bag at this time and import the parts as two bags")
            continue
        request, stream = images[message.topic], streams[message.topic]
        image = image_data(msg, message.msgtype)
        problem = colour_problem(image) if request.role == COLOUR else depth_problem(image)
        if problem:
            raise BagError(f"{at}: {problem}")
        kind = compressed_kind(image) if image.compressed else "raw"
        size = image.size
        if message.topic not in first:
            if image.compressed:
                size = _decoded_size(image, request.role, at)
            stream.size, stream.kind = size, kind
            first[message.topic] = (message.index, message.bag_ns, size)
        elif kind != stream.kind:
            raise BagError(f"{at}: a {kind} image where the topic's first message was {stream.kind}; one topic must "
                           "keep one encoding")
        elif size is not None and size != stream.size:
            index0, time0, _ = first[message.topic]
            raise BagError(f"{at}: image size changes from {stream.size[0]}x{stream.size[1]} (message {index0}, "
                           f"t = {stamp_text(time0)} s) to {size[0]}x{size[1]}")
        t = message.bag_ns
        if stamp == "header":
            t = header_ns(msg)
        column = columns[message.topic]
        column[0].append(message.index)
        column[1].append(t)
        column[2].append(message.bag_ns)
    for topic, stream in streams.items():
        index, stamps, bag_ns = (np.asarray(c, dtype=np.int64) for c in columns[topic])
        stream.index, stream.stamp, stream.bag_ns = index, stamps, bag_ns
        if stamp == "header" and stamps.size and not stamps.any():
            raise BagError(f"{where(source, topic)}: every header stamp is 0 (the publisher does not stamp its "
                           "images); pass --stamp bag to use the time the bag recorded each message")
    return scan


def _connections(reader: object, topics: list[str]) -> list:
    """The connections of ``topics``, in a fixed order: two walks over them index every message alike."""
    return [c for topic in topics for c in reader.topics[topic].connections]


def _decoded_size(image: ImageData, role: str, at: str) -> tuple[int, int]:
    try:
        decoded = decode_colour(image) if role == COLOUR else decode_depth_mm(image)
    except EncodingError as exc:
        raise BagError(f"{at}: {exc}") from exc
    return int(decoded.shape[1]), int(decoded.shape[0])


def output_camera(scan: BagScan, colour_topic: str, depth_topic: str | None, undistort: bool,
                  ignore_distortion: bool) -> tuple[CameraModel, list[str]]:
    """The camera of the written images, after checking it against the image sizes; and notes for the report.

    Refuses (BagError) an unusable K, a camera_info whose size differs from the colour images, depth images
    of another size than the colour ones, and non-zero distortion unless ``undistort`` (the images are
    undistorted and the new K is returned) or ``ignore_distortion``.
    """
    source, camera = scan.source, scan.camera
    at = where(source, scan.camera_topic)
    if camera is None:  # topic_connections saw messages, but keep the check here
        raise BagError(f"{at}: no camera_info message")
    problem = camera.problem()
    if problem:
        raise BagError(f"{at}: camera_info {problem}")
    colour = scan.streams[colour_topic]
    if colour.size != (camera.width, camera.height):
        raise BagError(f"{at}: camera_info says {camera.width}x{camera.height} but the images on {colour_topic} are "
                       f"{colour.size[0]}x{colour.size[1]}; the camera_info must be the colour camera's (at the "
                       "resolution it records)")
    if depth_topic is not None:
        depth = scan.streams[depth_topic]
        if depth.size != colour.size:
            raise BagError(f"{where(source, depth_topic)}: depth images are {depth.size[0]}x{depth.size[1]} but the "
                           f"colour images on {colour_topic} are {colour.size[0]}x{colour.size[1]}; gaft needs depth "
                           "registered to the colour camera (e.g. a RealSense's aligned_depth_to_color topic)")
    notes = []
    if not camera.distorted:
        return camera, notes
    if undistort:
        try:
            return undistorted(camera), [f"undistorted ({camera.describe()})"]
        except ValueError as exc:
            raise BagError(f"{at}: {exc}") from exc
    if ignore_distortion:
        return camera, [f"distortion ignored ({camera.describe()})"]
    raise BagError(f"{at}: the camera has non-zero distortion ({camera.distortion_model or 'unnamed model'}, "
                   f"D = [{', '.join(f'{d:g}' for d in camera.D)}]), and gaft's prior assumes undistorted pinhole "
                   "images: pass --undistort true to undistort colour and depth with OpenCV (camera.json then holds "
                   "the new K), or --ignore_distortion true to import the images as recorded")


def selected_images(reader: object, scan: BagScan, wanted: Mapping[str, Mapping[int, object]]
                    ) -> Iterator[tuple[object, str, ImageData]]:
    """``(key, topic, image)`` for every wanted message (``wanted[topic][index] = key``), in bag order.

    ``reader`` is an open reader of the scanned bag (the scan's or a new one). Messages not wanted are skipped
    before deserialisation. A message whose receive time differs from the scan's means the bag changed in
    between; that raises.
    """
    times = {topic: dict(zip(s.index.tolist(), s.bag_ns.tolist())) for topic, s in scan.streams.items()}
    for message in walk(reader, scan.source, _connections(reader, scan.topics)):
        keys = wanted.get(message.topic)
        if not keys or message.index not in keys:
            continue
        if times[message.topic].get(message.index) != message.bag_ns:
            raise BagError(f"{where(scan.source, message.topic, message.index, message.bag_ns)}: not the message the "
                           "scan found at this index; was the bag modified during the import?")
        msg = deserialize(reader, scan.source, message)
        yield keys[message.index], message.topic, image_data(msg, message.msgtype)

