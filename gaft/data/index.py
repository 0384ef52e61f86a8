"""Building a traversal set's ``manifest.csv`` from RGB and depth folders (``gaft data index``)."""

from __future__ import annotations

import csv
import io
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from gaft.data.rgbd import DEPTH_SUFFIXES, RGB_SUFFIXES, DatasetError
from gaft.io import atomic_write


@dataclass
class IndexResult:
    pairs: list[tuple[str, str, str]]  # (rgb, depth, sequence), paths relative to ROOT
    rgb_only: list[str]
    depth_only: list[str]
    ambiguous: list[str]  # a key with several files on one side (a.png and a.jpg)


def _files_by_key(root: Path, folder: Path, suffixes: Iterable[str]) -> tuple[dict[str, str], list[str]]:
    found: dict[str, list[str]] = {}
    for path in sorted(folder.rglob("*")):
        if path.is_file() and path.suffix.lower() in suffixes and not path.name.startswith("."):
            key = path.relative_to(folder).with_suffix("").as_posix()
            found.setdefault(key, []).append(path.relative_to(root).as_posix())
    unique = {k: v[0] for k, v in found.items() if len(v) == 1}
    ambiguous = [p for v in found.values() if len(v) > 1 for p in v]
    return unique, ambiguous


def index_folder(root: str | os.PathLike, rgb_dir: str = "rgb", depth_dir: str = "depth",
                 sequence_from_dir: bool = False) -> IndexResult:
    """Pair RGB and depth files with the same path below their folders (same stem, same subfolder).

    With ``sequence_from_dir`` the subfolder of a file below ``rgb_dir`` names its sequence.
    """
    root = Path(root)
    folders = {"rgb": root / rgb_dir, "depth": root / depth_dir}
    for what, folder in folders.items():
        if not folder.is_dir():
            raise DatasetError(f"{what} folder {folder} does not exist")
    real_rgb, real_depth = (Path(os.path.realpath(folder)) for folder in folders.values())
    if real_rgb.is_relative_to(real_depth) or real_depth.is_relative_to(real_rgb):
        how = "are the same folder" if real_rgb == real_depth else "are nested (one folder holds the other)"
        raise DatasetError(f"rgb_dir {rgb_dir!r} and depth_dir {depth_dir!r} {how}: {real_rgb}, {real_depth}; "
                           "RGB and depth files must lie in separate folders (e.g. rgb/ and depth/)")
    rgb, amb_rgb = _files_by_key(root, folders["rgb"], RGB_SUFFIXES)
    depth, amb_depth = _files_by_key(root, folders["depth"], DEPTH_SUFFIXES)
    keys = sorted(set(rgb) & set(depth))
    pairs = [(rgb[k], depth[k], Path(k).parent.as_posix() if sequence_from_dir and "/" in k else "") for k in keys]
    return IndexResult(pairs, sorted(rgb[k] for k in set(rgb) - set(depth)),
                       sorted(depth[k] for k in set(depth) - set(rgb)), amb_rgb + amb_depth)


def write_manifest(path: str | os.PathLike, pairs: list[tuple[str, str, str]], with_sequence: bool) -> None:
    """Write ``manifest.csv`` atomically from (rgb, depth, sequence) rows."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["rgb", "depth", "sequence"] if with_sequence else ["rgb", "depth"])
    for rgb, depth, sequence in pairs:
        writer.writerow([rgb, depth, sequence] if with_sequence else [rgb, depth])
    atomic_write(path, buffer.getvalue())
