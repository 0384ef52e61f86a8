"""On-disk cache of priors written by ``gaft prior`` and read by Stage 1 loaders.

``DIR/prior.json`` records what made the cache: the prior's name and parameters and the preprocessing
(they must match to reuse the folder) and, under ``data``, the sha256 of the traversal set's manifest
and camera files (a loader refuses a folder made from another set). One ``DIR/<frame id>.npz`` per
frame holds float32 ``prior`` (M*) and ``valid`` (W_valid), both [size, size], ``failure`` ('' or the
reason the frame's prior is invalid) and ``inputs``, the fingerprint of the files it was computed from
(JSON: depth path, size, mtime_ns and sha256; camera path and sha256). ``DIR/inputs.json`` gathers the
fingerprints (with each frame's failure and median depth) so that a resumed run compares them without
opening every npz; a frame the index lacks (a run killed between two index writes) is read from its npz.
``DIR/prior.lock`` serialises writers. Files are written atomically, so an interrupted run never leaves
a half-written frame.

Format 2 adds the fingerprints; a format-1 folder (none) is refused with a message, never reused.
"""

from __future__ import annotations

import io
import json
import os
import socket
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from gaft.errors import UserError
from gaft.io import atomic_write, numpy_file_problem, write_json

PRIOR_JSON = "prior.json"
SUMMARY_JSON = "summary.json"
INDEX_JSON = "inputs.json"
LOCK_FILE = "prior.lock"
CACHE_FORMAT = 2
PARAMETER_KEYS = ("format", "prior", "preprocess")  # what must match to reuse a folder (``data`` may change)


class PriorFileError(UserError, ValueError):
    """One frame's npz cannot be read; the message names the file and says why."""


class PriorRecordError(UserError, ValueError):
    """A folder's ``prior.json`` cannot be read or is not a prior record; the message names it."""


class PriorLockedError(UserError, RuntimeError):
    """Another process holds the prior folder's lock; the message names the lock file and its pid."""


# The depth map's camera is the one of the pixels nearest neighbour copied (docs/method.md §14 D3.3); folders
# made before, when depth was back-projected with the RGB image's camera, lack the key and are refused.
DEPTH_CAMERA = "nearest"


def cache_record(params: dict, size: int = 224, crop: int = 448) -> dict:
    """What identifies a cache: prior parameters and the preprocessing that fed them."""
    return {"format": CACHE_FORMAT, "prior": dict(params),
            "preprocess": {"size": int(size), "crop": int(crop), "depth_camera": DEPTH_CAMERA}}


def parameters(record: dict) -> dict:
    """The part of a ``prior.json`` record that must match to reuse the folder (format, prior, preprocessing)."""
    return {key: record[key] for key in PARAMETER_KEYS if key in record}


def old_format_message(path: Path, record: dict) -> str | None:
    """Why the record at ``path`` belongs to a folder of another cache format, or None."""
    found = record.get("format")
    if found == CACHE_FORMAT:
        return None
    return (f"{path} is a prior folder of format {found!r}; this gaft writes and reads format {CACHE_FORMAT}, which "
            "records a fingerprint of every frame's depth and camera files (so that a changed frame is never "
            "reused). Rerun 'gaft prior' on it with --overwrite true (every frame is recomputed), or use a new --out")


def read_record(out_dir: str | os.PathLike) -> dict | None:
    path = Path(out_dir) / PRIOR_JSON
    if not path.exists():
        return None
    try:
        record = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise PriorRecordError(f"{path} is not a readable prior record: {exc}") from exc
    if not isinstance(record, dict):
        raise PriorRecordError(f"{path} is not a prior record: expected a JSON object with format, prior, preprocess")
    return record


def record_mismatch(out_dir: str | os.PathLike, wanted: dict, recorded_as: str = "in the folder",
                    requested_as: str = "requested") -> tuple[dict | None, str | None]:
    """``(record, why)``: the folder's ``prior.json`` (None when it has none) and why it cannot serve priors
    made as ``wanted`` (a :func:`cache_record`): another cache format, or every differing key of format,
    prior and preprocessing with both values; ``why`` is None when it can. The one check of a folder's
    parameters, for ``gaft prior`` (resume or refuse) and Stage 1 loaders (refuse).

    Raises :class:`PriorRecordError` when ``prior.json`` cannot be read.
    """
    from gaft.records import differences

    path = Path(out_dir) / PRIOR_JSON
    record = read_record(out_dir)
    if record is None:
        return None, None
    stale = old_format_message(path, record)
    if stale:
        return record, stale
    found = parameters(record)
    if found == wanted:
        return record, None
    form = f"{{key}}: {{recorded}} {recorded_as}, {{requested}} {requested_as}"
    details = "; ".join(differences(found, wanted, form))
    return record, f"{path} was made with other parameters ({details})"


def prior_file(out_dir: str | os.PathLike, frame_id: str) -> Path:
    return Path(out_dir) / f"{frame_id}.npz"


def write_prior(out_dir: str | os.PathLike, frame_id: str, prior: np.ndarray, valid: np.ndarray,
                failure: str | None = None, inputs: dict | None = None) -> Path:
    """Write one frame's ``prior`` and ``valid`` ([S, S] float32) and its input fingerprint atomically."""
    buffer = io.BytesIO()
    np.savez_compressed(buffer, prior=np.asarray(prior, dtype=np.float32), valid=np.asarray(valid, dtype=np.float32),
                        failure=np.array(failure or ""), inputs=np.array(json.dumps(inputs or {}, sort_keys=True)))
    path = prior_file(out_dir, frame_id)
    atomic_write(path, buffer.getvalue())
    return path


def _open(path: Path):
    problem = numpy_file_problem(path, "npz")
    if problem:
        raise PriorFileError(f"prior file {path} is not readable: {problem}")
    try:
        return np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise PriorFileError(f"prior file {path} is not readable: {exc}") from exc


def read_prior(out_dir: str | os.PathLike, frame_id: str, size: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(prior, valid), each [S, S] float32, of one frame; a clear error names the file when it is missing or bad."""
    path = prior_file(out_dir, frame_id)
    if not path.is_file():
        raise FileNotFoundError(f"prior file {path} does not exist (run 'gaft prior --out {out_dir}')")
    try:
        with _open(path) as data:
            prior, valid = data["prior"], data["valid"]
    except PriorFileError:
        raise
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
        raise PriorFileError(f"prior file {path} is not readable: {exc}") from exc
    if prior.shape != valid.shape or prior.ndim != 2 or (size is not None and prior.shape != (size, size)):
        raise PriorFileError(f"prior file {path}: expected prior and valid of shape {(size, size)}, got "
                         f"{prior.shape} and {valid.shape}")
    return prior.astype(np.float32, copy=False), valid.astype(np.float32, copy=False)


def read_frame_entry(out_dir: str | os.PathLike, frame_id: str) -> dict | None:
    """The index entry of one frame read from its npz (``inputs`` and ``failure``), or None if it has none."""
    try:
        with _open(prior_file(out_dir, frame_id)) as data:
            if "inputs" not in data.files:
                return None
            inputs = json.loads(str(data["inputs"]))
            failure = str(data["failure"]) if "failure" in data.files else ""
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        return None  # unreadable: the frame is computed again
    return {"inputs": inputs, "failure": failure} if inputs else None


def read_index(out_dir: str | os.PathLike) -> dict[str, dict]:
    """Frame id → ``{"inputs": ..., "failure": ..., "median_depth": ...}`` from ``inputs.json`` ({} if absent)."""
    path = Path(out_dir) / INDEX_JSON
    if not path.is_file():
        return {}
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return {}  # the npz files hold the same fingerprints; the index only saves opening them
    frames = data.get("frames") if isinstance(data, dict) else None
    return frames if isinstance(frames, dict) else {}


def write_index(out_dir: str | os.PathLike, frames: dict[str, dict]) -> None:
    write_json(Path(out_dir) / INDEX_JSON, {"format": CACHE_FORMAT, "frames": frames}, indent=None,
               separators=(",", ":"))


class PriorLock:
    """``DIR/prior.lock``: one writer at a time on a prior folder (``fcntl.flock``, so a dead holder never blocks).

    The holder writes its pid and host into the file; a second writer refuses with
    :class:`PriorLockedError` naming them. ``shared=True`` takes a reader's lock (it waits for no
    reader, only refuses while a writer holds the folder) and creates no file.
    """

    def __init__(self, out_dir: str | os.PathLike, shared: bool = False) -> None:
        self.path = Path(out_dir) / LOCK_FILE
        self.shared = shared
        self._fd: int | None = None

    def holder(self) -> str:
        try:
            text = self.path.read_text().strip()
        except OSError:
            text = ""
        return text or "an unknown process"

    def acquire(self) -> PriorLock:
        import fcntl

        if self.shared:
            try:
                self._fd = os.open(self.path, os.O_RDONLY | getattr(os, "O_CLOEXEC", 0))
            except FileNotFoundError:
                return self  # no writer ever locked this folder
        else:
            self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o666)
        try:
            fcntl.flock(self._fd, (fcntl.LOCK_SH if self.shared else fcntl.LOCK_EX) | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(self._fd)
            self._fd = None
            raise PriorLockedError(
                f"{self.path} is held by {self.holder()}: another 'gaft prior' is writing this folder. Wait for it "
                "to finish (a second writer would mix its frames with the other's); the lock goes with the process"
            ) from None
        if not self.shared:
            os.ftruncate(self._fd, 0)
            os.write(self._fd, f"pid {os.getpid()} on {socket.gethostname()}\n".encode())
        return self

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor releases the flock
            self._fd = None

    def __enter__(self) -> PriorLock:
        return self.acquire()

    def __exit__(self, *exc: Any) -> None:
        self.release()
