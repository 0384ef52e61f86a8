"""Opening ROS 1 and ROS 2 bags through ``rosbags.highlevel.AnyReader``, checking topics, walking messages.

A ROS 1 bag is a ``.bag`` file; a ROS 2 bag is the folder holding ``metadata.yaml`` and its ``.db3`` or
``.mcap`` files (a storage file inside such a folder is accepted for the folder). Messages are
deserialised by the typestore built from the definitions stored in the bag; a bag without any (an old
ROS 2 recording) falls back to the Noetic or Humble standard types. ``rosbags`` is the optional extra
``ros`` (``pip install 'gaft[ros]'``) and is imported only when a bag is opened.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from gaft.data.bags.errors import BagError, where

ROS1_SUFFIX = ".bag"
ROS2_SUFFIXES = (".db3", ".mcap")
INSTALL_HINT = "reading bags needs the optional package rosbags: pip install 'gaft[ros]'"


@dataclass(frozen=True)
class BagSource:
    """One recording: what ``AnyReader`` opens and the name its frames carry (the ``sequence``)."""

    path: Path  # a ROS 1 .bag file, or a ROS 2 folder with metadata.yaml
    name: str  # the file's stem or the folder's name

    @property
    def ros2(self) -> bool:
        return self.path.suffix != ROS1_SUFFIX

    def __str__(self) -> str:
        return str(self.path)


def require_rosbags() -> None:
    """Raise :class:`BagError` with the install command when rosbags is missing."""
    try:
        import rosbags.highlevel  # noqa: F401
    except ImportError as exc:
        raise BagError(INSTALL_HINT) from exc


def resolve_bag(path: str | Path) -> BagSource:
    """The recording at ``path`` (a ``.bag`` file, a ROS 2 folder, or a ``.db3``/``.mcap`` file in one)."""
    path = Path(path)
    if not path.exists():
        raise BagError(f"bag {path} does not exist")
    if path.is_dir():
        if not (path / "metadata.yaml").is_file():
            raise BagError(f"bag {path}: a folder, but without metadata.yaml; expected a ROS 2 bag folder (with "
                           "metadata.yaml and .db3/.mcap files) or a ROS 1 .bag file")
        return BagSource(path, path.name)
    suffix = path.suffix.lower()
    if suffix == ROS1_SUFFIX:
        return BagSource(path, path.stem)
    if suffix in ROS2_SUFFIXES:
        if (path.parent / "metadata.yaml").is_file():
            return BagSource(path.parent, path.parent.name)
        raise BagError(f"bag {path}: a ROS 2 storage file without metadata.yaml beside it; ROS 2 bags are read "
                       "as the folder holding metadata.yaml and the storage files (recreate it with "
                       f"'ros2 bag reindex {path.parent}')")
    raise BagError(f"bag {path}: expected a ROS 1 .bag file or a ROS 2 bag folder (metadata.yaml with .db3 or "
                   f".mcap files), got a {suffix or 'suffix-less'} file")


def unique_names(sources: Sequence[BagSource]) -> None:
    """Raise when two bags would give their frames the same sequence name."""
    seen: dict[str, BagSource] = {}
    for source in sources:
        if source.name in seen and seen[source.name].path.resolve() != source.path.resolve():
            raise BagError(f"bags {seen[source.name]} and {source} have the same name {source.name!r}; frames are "
                           "named after their bag, so rename one of them")
        seen[source.name] = source


@contextmanager
def open_bag(source: BagSource) -> Iterator[object]:
    """An open ``AnyReader`` on ``source``; rosbags' errors become :class:`BagError` naming the bag."""
    require_rosbags()
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE if source.ros2 else Stores.ROS1_NOETIC)
    try:
        reader = AnyReader([source.path], default_typestore=store)
        reader.open()
    except (AnyReaderError, OSError) as exc:
        raise BagError(f"bag {source}: cannot be read: {exc}") from exc
    try:
        yield reader
    finally:
        reader.close()


def topic_connections(reader: object, source: BagSource, topic: str, accepted: Sequence[str],
                      option: str) -> list:
    """The connections of ``topic``, checked to exist, carry one of ``accepted`` types and hold messages.

    ``option`` names the command-line option that gave the topic, for the message.
    """
    topics = reader.topics
    if topic not in topics:
        listing = ", ".join(f"{name} ({info.msgtype}, {info.msgcount})" for name, info in sorted(topics.items()))
        raise BagError(f"bag {source}: no topic {topic!r} (given by {option}); its topics are: {listing or 'none'}")
    info = topics[topic]
    types = {c.msgtype for c in info.connections}
    wrong = sorted(types - set(accepted))
    if wrong:
        raise BagError(f"{where(source, topic)}: carries {', '.join(wrong)}, expected {' or '.join(accepted)} "
                       f"(given by {option})")
    if not info.msgcount:
        raise BagError(f"{where(source, topic)}: the topic has no messages (given by {option})")
    return list(info.connections)


@dataclass(frozen=True)
class Message:
    """One message of a walk through a bag: its topic, index in that topic, receive time and raw bytes."""

    topic: str
    index: int
    bag_ns: int
    msgtype: str
    raw: bytes


def walk(reader: object, source: BagSource, connections: Sequence) -> Iterator[Message]:
    """Messages of ``connections`` in the order the bag stores them (receive time), indexed per topic.

    Two walks over the same connections give every message the same index.
    """
    from rosbags.highlevel import AnyReaderError

    counts: dict[str, int] = {}
    try:
        for connection, bag_ns, raw in reader.messages(connections=list(connections)):
            index = counts.get(connection.topic, 0)
            counts[connection.topic] = index + 1
            yield Message(connection.topic, index, int(bag_ns), connection.msgtype, raw)
    except AnyReaderError as exc:
        raise BagError(f"bag {source}: cannot be read: {exc}") from exc


def deserialize(reader: object, source: BagSource, message: Message) -> object:
    """The message object, deserialised by the bag's typestore."""
    from rosbags.highlevel import AnyReaderError

    try:
        return reader.deserialize(message.raw, message.msgtype)
    except (AnyReaderError, ValueError, IndexError) as exc:
        raise BagError(f"{where(source, message.topic, message.index, message.bag_ns)}: cannot be deserialised as "
                       f"{message.msgtype}: {exc}") from exc


def header_ns(msg: object) -> int | None:
    """``header.stamp`` in nanoseconds, or None for a message without a header."""
    header = getattr(msg, "header", None)
    if header is None:
        return None
    stamp = header.stamp
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
