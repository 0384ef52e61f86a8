"""Reading a manifest CSV: the one reader behind every ``manifest.csv`` gaft reads (docs/method.md §2).

A manifest is UTF-8 text (a byte-order mark is allowed) in CSV form: a header line naming the columns,
then one frame per line; blank lines are skipped and values are stripped. :func:`read_manifest` reads
the whole file and returns its rows with every problem it found, each with its line, so that a reader
(:mod:`gaft.data.hazard`, :mod:`gaft.data.rgbd`, ``gaft detect``'s manifest source) adds its own checks
and reports all problems at once:

- a line that is not UTF-8 (a manifest saved as Latin-1 or cp1252) is a problem of that line, naming the
  first bad byte, and the other lines are read — not a ``UnicodeDecodeError`` of the whole file;
- a line with another number of fields than the header is a problem of that line;
- a header without a required column, with an unknown column (where the reader says so) or a repeated
  one is a problem of line 1, and no rows are returned.

Whole-file problems (no file, an empty file) raise :class:`ManifestFileError`.
"""

from __future__ import annotations

import csv
import io
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from gaft.errors import UserError

BOM = "\ufeff"
MIN_FRAME_SIDE = 4  # pixels: a smaller frame (a 1×1 placeholder) holds no scene to featurise or fit a plane to


class ManifestFileError(UserError, ValueError):
    """The manifest file is missing or empty; the message names it (``line``: 1 for an empty file)."""

    def __init__(self, path: Path, line: int | None, reason: str) -> None:
        super().__init__(f"{path}:{line}: {reason}" if line is not None else f"{path}: {reason}")
        self.path, self.line, self.reason = path, line, reason


@dataclass(frozen=True)
class ManifestLine:
    """One frame line of a manifest: its 1-based line number (the header is line 1) and its values."""

    line: int
    values: dict[str, str]  # column → stripped value

    def get(self, column: str, default: str = "") -> str:
        return self.values.get(column, default)


@dataclass
class Manifest:
    """A manifest as read: its columns, its lines, and every problem found (``(line or None, message)``)."""

    path: Path
    columns: list[str]
    lines: list[ManifestLine] = field(default_factory=list)
    problems: list[tuple[int | None, str]] = field(default_factory=list)

    @property
    def header_ok(self) -> bool:
        """False when the header itself was refused (and no lines were read)."""
        return not any(line == 1 for line, _ in self.problems)


def read_manifest(path: str | os.PathLike, required: Sequence[str], optional: Sequence[str] = (), *,
                  form: str, allow_unknown: bool = True) -> Manifest:
    """Read ``path`` as a manifest with the ``required`` and ``optional`` columns.

    Args:
        form: the header as the reader documents it (``path,label,scenario[,sequence]``), for messages.
        allow_unknown: whether columns outside ``required`` + ``optional`` are accepted (and ignored).

    Raises:
        ManifestFileError: the file does not exist, cannot be read or is empty.
    """
    path = Path(path)
    if not path.is_file():
        raise ManifestFileError(path, None, "manifest not found")
    data = path.read_bytes()
    text = data.decode("utf-8", errors="surrogateescape").removeprefix(BOM)
    reader = csv.reader(io.StringIO(text, newline=""))
    header = next(reader, None)
    if header is None or not any(h.strip() for h in header):
        raise ManifestFileError(path, 1, f"empty file; expected a header line {form}")
    manifest = Manifest(path, [h.strip() for h in header])
    bad = _not_utf8(header)
    if bad:
        manifest.problems.append((1, bad))
        return manifest
    missing = [c for c in required if c not in manifest.columns]
    unknown = [] if allow_unknown else [c for c in manifest.columns if c not in (*required, *optional)]
    repeated = sorted({c for c in manifest.columns if manifest.columns.count(c) > 1})
    if missing or unknown or repeated:
        parts = [f"missing column(s) {', '.join(missing)}" if missing else "",
                 f"unknown column(s) {', '.join(unknown)}" if unknown else "",
                 f"repeated column(s) {', '.join(repeated)}" if repeated else ""]
        manifest.problems.append((1, f"{'; '.join(p for p in parts if p)}; the header must be {form}, got "
                                     f"{','.join(manifest.columns)}"))
        return manifest
    start = 2
    for values in reader:
        line, start = start, reader.line_num + 1  # a quoted field may span lines: report where the row starts
        if not any(v.strip() for v in values):
            continue
        bad = _not_utf8(values)
        if bad:
            manifest.problems.append((line, bad))
            continue
        if len(values) != len(manifest.columns):
            manifest.problems.append((line, f"expected {len(manifest.columns)} fields, got {len(values)} "
                                            f"(header: {','.join(manifest.columns)})"))
            continue
        manifest.lines.append(ManifestLine(line, {c: v.strip() for c, v in zip(manifest.columns, values,
                                                                                strict=True)}))
    return manifest


def _not_utf8(values: Sequence[str]) -> str | None:
    """Why a line's values are not UTF-8 text (undecodable bytes survive as lone surrogates), or None."""
    for value in values:
        for char in value:
            if "\udc80" <= char <= "\udcff":
                byte = ord(char) - 0xDC00
                return (f"not UTF-8 text (byte 0x{byte:02x} in {value.encode('utf-8', 'surrogateescape')!r}); "
                        "save the manifest as UTF-8")
    return None


def timestamp_problem(value: str) -> str | None:
    """Why a ``timestamp`` value is not a time in seconds (a finite number, e.g. since the epoch), or None.

    An empty value is no timestamp; ``yesterday``, ``nan`` or ``1e400`` are refused.
    """
    import math

    if not value:
        return None
    try:
        seconds = float(value)
    except ValueError:
        return f"timestamp {value!r} is not a number of seconds"
    return None if math.isfinite(seconds) else f"timestamp {value!r} is not a finite number of seconds"
