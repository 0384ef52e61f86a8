"""Frames read ahead of the detector for ``gaft detect``: files decoded by a few threads, streams by one.

OpenCV decodes without holding the GIL, so a pool of threads keeps the detector busy on image files;
a video, a camera or a bag is read sequentially by one background thread. Both hand frames on in input
order, at most :data:`READ_AHEAD` ahead.
"""

from __future__ import annotations

import queue
import threading
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor

from gaft.deploy.frames import Frame, FrameSource

DECODE_WORKERS = 4  # most threads decoding image files
READ_AHEAD = 32  # frames decoded ahead of the detector

_DONE = object()


def threaded(frames: Iterator[Frame], limit: int | None, stop: threading.Event) -> Iterator[Frame]:
    """Frames of a sequential reader (video, camera, bag), read by a background thread a few frames ahead."""
    ahead: queue.Queue = queue.Queue(maxsize=READ_AHEAD)

    def produce() -> None:
        try:
            for count, frame in enumerate(frames, start=1):
                ahead.put(frame)
                if stop.is_set() or (limit is not None and count >= limit):
                    break
            ahead.put(_DONE)
        except BaseException as err:  # handed to the consumer, which raises it
            ahead.put(err)

    worker = threading.Thread(target=produce, name="gaft-detect-reader", daemon=True)
    worker.start()
    try:
        while True:
            item = ahead.get()
            if item is _DONE:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        while worker.is_alive():  # unblock a producer waiting on a full queue
            try:
                ahead.get(timeout=0.05)
            except queue.Empty:
                pass
        worker.join()


def pooled(readers: Iterator[Callable[[], Frame]], limit: int | None, workers: int) -> Iterator[Frame]:
    """Frames of a file reader, decoded by ``workers`` threads up to :data:`READ_AHEAD` frames ahead, in order."""
    pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="gaft-detect-decode")
    pending: deque = deque()
    try:
        for count, read in enumerate(readers, start=1):
            pending.append(pool.submit(read))
            if len(pending) >= READ_AHEAD:
                yield pending.popleft().result()
            if limit is not None and count >= limit:
                break
        while pending:
            yield pending.popleft().result()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def batches(source: FrameSource, size: int, limit: int | None, stop: threading.Event,
            workers: int) -> Iterator[list[Frame]]:
    """Batches of ``size`` frames in input order, decoded ahead of the detector."""
    readers = getattr(source, "readers", None)
    frames = pooled(readers(), limit, workers) if readers is not None else threaded(iter(source), limit, stop)
    batch: list[Frame] = []
    for frame in frames:
        batch.append(frame)
        if len(batch) == size:
            yield batch
            batch = []
    if batch:
        yield batch
