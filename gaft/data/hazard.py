"""The Stage-2 hazard set (docs/method.md §2.2).

``ROOT/manifest.csv`` with ``path,label,scenario[,sequence][,frame_id]``.

:meth:`HazardManifest.load` validates the whole manifest before any compute and raises one
:class:`ManifestError` that lists every problem with its file and line: among them an image whose
header or end marker is missing (truncated), a path that leaves the root (unless
``allow_outside_root``), and scenario names that differ only in case.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from gaft.data.image_header import ImageHeaderError, image_header
from gaft.data.manifest import MIN_FRAME_SIDE, Manifest, ManifestFileError, read_manifest, timestamp_problem
from gaft.data.root import OUTSIDE_ROOT_HINT, RootGuard
from gaft.errors import UserError

MANIFEST_NAME = "manifest.csv"
REQUIRED_COLUMNS = ("path", "label", "scenario")
OPTIONAL_COLUMNS = ("sequence", "frame_id")
HEADER_FORM = "path,label,scenario[,sequence][,frame_id]"


@dataclass(frozen=True)
class ManifestProblem:
    file: str
    line: int | None  # 1-based line of the CSV (the header is line 1); None for whole-file problems
    message: str

    def __str__(self) -> str:
        return f"{self.file}:{self.line}: {self.message}" if self.line is not None else f"{self.file}: {self.message}"


class ManifestError(UserError, ValueError):
    """Every problem found in a manifest, one per line of the message (``problems`` holds them)."""

    def __init__(self, problems: list[ManifestProblem]) -> None:
        self.problems = list(problems)
        count = len(self.problems)
        listing = "\n".join(f"  {p}" for p in self.problems)
        # one problem is one line (it names its file and line); several are listed under their count
        super().__init__(f"1 problem in the hazard manifest: {self.problems[0]}" if count == 1 else
                         f"{count} problems in the hazard manifest:\n{listing}")


@dataclass(frozen=True)
class HazardRow:
    path: str  # relative to the root
    label: int  # 1 hazard, 0 normal
    scenario: str  # "" for normals
    sequence: str  # "" when the manifest has no sequence column
    frame_id: str  # defaults to path
    line: int  # line of the manifest


@dataclass
class HazardManifest:
    """A validated hazard set."""

    root: Path
    rows: list[HazardRow] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, i: int) -> HazardRow:
        return self.rows[i]

    @property
    def scenarios(self) -> list[str]:
        return sorted({r.scenario for r in self.rows if r.label == 1})

    @property
    def labels(self) -> np.ndarray:
        return np.array([r.label for r in self.rows], dtype=np.int8)

    def read_rgb(self, i: int) -> np.ndarray:
        """Image of row ``i`` as uint8 RGB [H, W, 3]."""
        row = self.rows[i]
        file = self.root / row.path
        bgr = cv2.imread(str(file), cv2.IMREAD_COLOR)
        if bgr is None:
            raise OSError(f"{self.root / MANIFEST_NAME}:{row.line}: cannot read image {file}")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    @classmethod
    def load(cls, root: str | Path, decode: bool = False, allow_outside_root: bool = False) -> HazardManifest:
        """Read and validate ``root/manifest.csv``.

        Args:
            root: folder of the hazard set; paths in the manifest are relative to it.
            decode: fully decode every image to prove it is readable (slow). By default a file must
                exist, its header must give a size and 1 to 4 channels, and a PNG or JPEG must end with
                its end marker (a truncated file does not).
            allow_outside_root: accept paths that leave ``root`` (absolute, ``..``, a symlink out), for
                a shared image store.

        Raises:
            ManifestError: listing every problem (missing columns, bad labels, positives without a
                scenario, normals with one, fewer than two scenarios, scenarios differing only in case,
                duplicate paths or frame ids, missing, truncated or unreadable files, paths outside the root).
        """
        root = Path(root)
        name = str(root / MANIFEST_NAME)
        manifest, problems = _read_lines(root / MANIFEST_NAME)
        checker = _LineChecker(root, manifest.columns, decode, None if allow_outside_root else RootGuard(root))
        rows: list[HazardRow] = []
        for entry in manifest.lines:
            row, messages = checker.check(entry.line, entry.values)
            problems += [ManifestProblem(name, entry.line, message) for message in messages]
            if row is not None:
                rows.append(row)
        problems += [ManifestProblem(name, line, message) for line, message in checker.case_problems()]
        problems += [ManifestProblem(name, None, message) for message in _set_problems(checker, rows, problems)]
        if problems:
            raise ManifestError(problems)
        return cls(root=root, rows=rows)


def _read_lines(file: Path) -> tuple[Manifest, list[ManifestProblem]]:
    """The manifest as read and the problems of its lines' form (width, encoding); raises
    :class:`ManifestError` when the file cannot be read or its header lacks what the set needs."""
    name = str(file)
    try:
        manifest = read_manifest(file, REQUIRED_COLUMNS, OPTIONAL_COLUMNS, form=HEADER_FORM)
    except ManifestFileError as exc:
        raise ManifestError([ManifestProblem(name, exc.line, exc.reason)]) from exc
    problems = [ManifestProblem(name, line, message) for line, message in manifest.problems]
    if not manifest.header_ok:
        raise ManifestError(problems)
    return manifest, problems


@dataclass
class _LineChecker:
    """The checks of one manifest line, given what the lines before it established (the paths and frame
    ids seen, the scenario spellings); ``guard`` is None when paths may leave the root."""

    root: Path
    columns: list[str]
    decode: bool
    guard: RootGuard | None
    spellings: dict[str, dict[str, int]] = field(default_factory=dict)  # casefolded scenario → spelling → first line
    seen_path: dict[str, int] = field(default_factory=dict)
    seen_id: dict[str, int] = field(default_factory=dict)
    positive_scenarios: set[str] = field(default_factory=set)  # counted on every positive line, even a bad one

    def check(self, line: int, get: dict[str, str]) -> tuple[HazardRow | None, list[str]]:
        """The row of line ``line`` (None when a problem leaves it out) and the line's problems, in order.

        A bad timestamp is reported but keeps the row; a frame id repeated only because it defaults to a
        repeated path leaves the row out without a second message."""
        path, label_text, scenario = get["path"], get["label"], get["scenario"]
        frame_id = get.get("frame_id") or path
        messages: list[str] = []
        stamp = timestamp_problem(get.get("timestamp", ""))
        if stamp:  # read by gaft detect --evaluate for the event metrics (docs/method.md §14 D2.3)
            messages.append(stamp)
        if label_text == "1" and scenario:
            self.positive_scenarios.add(scenario)
            self.spellings.setdefault(scenario.casefold(), {}).setdefault(scenario, line)
        ok = self._fields_ok(path, label_text, scenario, messages)
        ok &= self._unique(line, path, frame_id, messages)  # each check runs (and records) whatever the others found
        ok &= self._file_ok(path, messages)
        return (HazardRow(path, int(label_text), scenario, get.get("sequence", ""), frame_id, line) if ok else None,
                messages)

    def _fields_ok(self, path: str, label_text: str, scenario: str, messages: list[str]) -> bool:
        """A path, a 0/1 label, and a scenario exactly on positives."""
        ok = True
        if not path:
            messages.append("empty path")
            ok = False
        if label_text not in ("0", "1"):
            messages.append(f"label must be 0 or 1, got {label_text!r}")
            ok = False
        elif label_text == "1" and not scenario:
            messages.append("positive (label 1) without a scenario")
            ok = False
        elif label_text == "0" and scenario:
            messages.append(f"normal (label 0) has scenario {scenario!r}; leave it empty")
            ok = False
        return ok

    def _unique(self, line: int, path: str, frame_id: str, messages: list[str]) -> bool:
        """The path and the frame id not seen on an earlier line (the first line of each is remembered)."""
        ok = True
        if path in self.seen_path:
            messages.append(f"duplicate path {path!r} (first on line {self.seen_path[path]})")
            ok = False
        elif path:
            self.seen_path[path] = line
        if frame_id in self.seen_id:
            if frame_id != path or "frame_id" in self.columns:
                messages.append(f"duplicate frame_id {frame_id!r} (first on line {self.seen_id[frame_id]})")
            ok = False
        else:
            self.seen_id[frame_id] = line
        return ok

    def _file_ok(self, path: str, messages: list[str]) -> bool:
        """The path inside the root (unless allowed out) and a readable image there."""
        if not path:
            return True  # reported as an empty path
        outside = self.guard.problem(path) if self.guard is not None else None
        if outside:
            messages.append(f"path {path!r} leaves the root {self.root}: {outside}; {OUTSIDE_ROOT_HINT}")
            return False
        image = self.root / path
        if not image.is_file():
            messages.append(f"file {path!r} not found under {self.root}")
            return False
        unreadable = _unreadable(image, self.decode)
        if unreadable:
            messages.append(f"file {path!r} is not a readable image: {unreadable}")
            return False
        return True

    def case_problems(self) -> list[tuple[int, str]]:
        """``(line, message)`` for every positive scenario spelt another way than on its first line."""
        problems = []
        for spelled in self.spellings.values():
            if len(spelled) > 1:
                (first, first_line), *others = sorted(spelled.items(), key=lambda item: item[1])
                problems += [(line, f"scenario {other!r} differs from {first!r} (line {first_line}) only in case; "
                                    "spell each scenario one way (LOSO would hold them out as two scenarios)")
                             for other, line in others]
        return problems


def _set_problems(checker: _LineChecker, rows: list[HazardRow], problems: list[ManifestProblem]) -> list[str]:
    """What LOSO needs of the whole set: positives of two scenarios, and normals (asked only of a manifest
    with no other problem, ``problems`` being those found so far)."""
    declared = sorted(checker.positive_scenarios)
    found = []
    if len(declared) < 2:
        found.append(f"LOSO needs positives of at least two scenarios, found {declared or 'none'}")
    if not any(r.label == 0 for r in rows) and not problems and not found:
        found.append("no normal frames (label 0)")
    return found


def _unreadable(path: Path, decode: bool) -> str | None:
    """Why ``path`` is not a usable image (its header, its end, its size, or with ``decode`` its pixels), or None."""
    try:
        header = image_header(path)
    except ImageHeaderError as exc:
        return str(exc)
    except OSError as exc:
        return f"it cannot be read ({exc.strerror or exc})"
    if min(header.width, header.height) < MIN_FRAME_SIDE:
        return (f"it is {header.width}×{header.height} pixels; a hazard frame needs at least "
                f"{MIN_FRAME_SIDE}×{MIN_FRAME_SIDE}")
    if decode and cv2.imread(str(path), cv2.IMREAD_COLOR) is None:
        return "OpenCV cannot decode its pixels"
    return None
