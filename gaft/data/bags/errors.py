"""The error of bag reading and dataset building: it names the bag, the topic, the message and what was expected."""

from __future__ import annotations

from gaft.data.bags.sync import stamp_text
from gaft.errors import UserError


class BagError(UserError, ValueError):
    """A bag, topic, message, events line or setting that cannot be used as given.

    The message names the bag (its path), the topic and the message (index in its topic and time) or the
    file and line, and says what was expected, so that it can be shown to a person as it is.
    """


def where(bag: object, topic: str | None = None, index: int | None = None, stamp_ns: int | None = None) -> str:
    """``"bag run1.bag, topic /camera/color, message 12 (t = 1700000000.100000000 s)"`` — the parts given."""
    text = f"bag {bag}"
    if topic is not None:
        text += f", topic {topic}"
    if index is not None:
        text += f", message {index}"
        if stamp_ns is not None:
            text += f" (t = {stamp_text(stamp_ns)} s)"
    elif stamp_ns is not None:
        text += f", t = {stamp_text(stamp_ns)} s"
    return text
