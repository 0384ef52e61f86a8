"""Files: atomic writes (every result, record and cache entry gaft writes goes through here) and file hashes.

The data go to a temporary file in the destination's folder, which then replaces the destination in one
``os.replace``: an interrupted run leaves either the old file or the new one, never half of one. The
temporary file is created with mode 0666 less the umask, as ``open`` would create the destination.
"""

from __future__ import annotations

import hashlib
import json
import os
import secrets
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any


@contextmanager
def atomic_open(path: str | os.PathLike) -> Iterator[IO[bytes]]:
    """Binary handle whose content replaces ``path`` when the block ends without an exception."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = _create_temporary(path)
    try:
        with os.fdopen(fd, "wb") as handle:
            yield handle
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _create_temporary(path: Path) -> tuple[int, Path]:
    """A new file beside ``path``; unlike ``tempfile.mkstemp`` (always 0600) it gets the user's umask."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0) | getattr(os, "O_CLOEXEC", 0)
    for _ in range(100):
        tmp = path.parent / f".{path.name}.{secrets.token_hex(4)}.tmp"
        try:
            return os.open(tmp, flags, 0o666), tmp
        except FileExistsError:
            continue
    raise FileExistsError(f"no free temporary name beside {path} after 100 tries")


def atomic_write(path: str | os.PathLike, data: bytes | str) -> Path:
    """Write ``data`` (text is UTF-8 encoded, newlines kept as given) to ``path`` atomically."""
    with atomic_open(path) as handle:
        handle.write(data.encode() if isinstance(data, str) else data)
    return Path(path)


def write_json(path: str | os.PathLike, data: Any, **kwargs: Any) -> Path:
    """``data`` as indented JSON with a final newline, written atomically."""
    kwargs.setdefault("indent", 2)
    return atomic_write(path, json.dumps(data, **kwargs) + "\n")


_SHA256: dict[tuple[str, int, int], str] = {}  # (real path, size, mtime_ns) → sha256, for this process


def file_sha256(path: str | os.PathLike) -> str:
    """sha256 of a file's bytes, read in 1 MiB blocks (weights files, adapter files, caches).

    Remembered per process for as long as the file keeps its size and modification time, so a weights
    file is read once however many modules, pairs or cache keys ask for its identity.
    """
    stat = os.stat(path)
    key = (os.path.realpath(path), stat.st_size, stat.st_mtime_ns)
    if key not in _SHA256:
        digest = hashlib.sha256()
        with open(path, "rb") as handle:
            for block in iter(lambda: handle.read(1 << 20), b""):
                digest.update(block)
        _SHA256[key] = digest.hexdigest()
    return _SHA256[key]


NPY_MAGIC = b"\x93NUMPY"
ZIP_MAGICS = (b"PK\x03\x04", b"PK\x05\x06")  # a zip with members; an empty zip


def numpy_file_problem(path: str | os.PathLike, kind: str) -> str | None:
    """Why ``path`` cannot be a NumPy ``kind`` file (``"npy"`` or ``"npz"``) judging by its first bytes, or None.

    ``np.load`` takes any file without the NumPy or zip signature for a pickle and, with pickle disabled,
    says "pickled data", which misleads about a truncated or foreign file; this says what the file is.
    """
    with open(path, "rb") as handle:
        head = handle.read(8)
    if (kind == "npy" and head.startswith(NPY_MAGIC)) or (kind == "npz" and head.startswith(ZIP_MAGICS)):
        return None
    if not head:
        return "the file is empty"
    if head.startswith(NPY_MAGIC):
        return "it is a single .npy array, expected an .npz archive (np.savez)"
    if head.startswith(ZIP_MAGICS):
        return "it is a zip archive (.npz), expected a single .npy array (np.save)"
    expected = "a .npy file (np.save) starts with \\x93NUMPY" if kind == "npy" else \
        "an .npz file (np.savez) is a zip archive starting with PK"
    return f"it is not a NumPy file: it starts with {head!r}, {expected}"
