"""``gaft data index``: build a traversal-set manifest from RGB and depth folders."""

from __future__ import annotations

import argparse
import sys

HELP = "dataset helpers: 'gaft data index ROOT' pairs RGB and depth files into manifest.csv"


def configure(parser: argparse.ArgumentParser) -> None:
    verbs = parser.add_subparsers(dest="verb", required=True, metavar="VERB")
    index = verbs.add_parser("index", help="write ROOT/manifest.csv pairing RGB and depth files with the same stem",
                             description="Pair RGB and depth files with the same path below their folders "
                                         "(same subfolder, same stem) and write ROOT/manifest.csv atomically. "
                                         "Files left unpaired are reported.")
    index.add_argument("root", help="traversal set folder (holds camera.json)")
    index.add_argument("--rgb-dir", default="rgb", help="RGB folder relative to ROOT (default: rgb)")
    index.add_argument("--depth-dir", default="depth", help="depth folder relative to ROOT (default: depth)")
    index.add_argument("--sequence-from-dir", action="store_true",
                       help="name each frame's sequence after its subfolder below --rgb-dir")
    index.add_argument("--overwrite", action="store_true", help="replace an existing manifest.csv")


def _show(title: str, paths: list[str], limit: int = 10) -> None:
    if not paths:
        return
    print(f"{title}: {len(paths)}", file=sys.stderr)
    for path in paths[:limit]:
        print(f"  {path}", file=sys.stderr)
    if len(paths) > limit:
        print(f"  ... and {len(paths) - limit} more", file=sys.stderr)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from gaft.data.rgbd import DEFAULT_CAMERA, MANIFEST, DatasetError, index_folder, write_manifest

    root = Path(args.root)
    target = root / MANIFEST
    if target.exists() and not args.overwrite:
        print(f"gaft data index: {target} exists; pass --overwrite to replace it", file=sys.stderr)
        return 1
    try:
        result = index_folder(root, args.rgb_dir, args.depth_dir, args.sequence_from_dir)
    except DatasetError as exc:
        print(f"gaft data index: {exc}", file=sys.stderr)
        return 1
    _show("RGB files without depth", result.rgb_only)
    _show("depth files without RGB", result.depth_only)
    _show("skipped: several files share one name (e.g. a.png and a.jpg)", result.ambiguous)
    stems: dict[str, str] = {}
    clashes = []
    for rgb, _, _ in result.pairs:
        stem = Path(rgb).stem
        if stem in stems:
            clashes.append(f"{rgb} and {stems[stem]}")
        stems.setdefault(stem, rgb)
    if clashes:
        _show("RGB files whose stems clash (frame ids are RGB stems and must be unique)", clashes)
        print("gaft data index: no manifest written; rename the files so that their stems are unique",
              file=sys.stderr)
        return 1
    if not result.pairs:
        print(f"gaft data index: no RGB/depth pairs found below {root / args.rgb_dir} and {root / args.depth_dir}",
              file=sys.stderr)
        return 1
    write_manifest(target, result.pairs, with_sequence=args.sequence_from_dir)
    sequences = len({s for _, _, s in result.pairs})
    print(f"wrote {target}: {len(result.pairs)} frames"
          + (f" in {sequences} sequence(s)" if args.sequence_from_dir else "")
          + f"; unpaired: {len(result.rgb_only)} RGB, {len(result.depth_only)} depth")
    if not (root / DEFAULT_CAMERA).is_file():
        print(f"note: {root / DEFAULT_CAMERA} does not exist yet; the set needs it (fx, fy, cx, cy or K, width, "
              "height, depth_scale)", file=sys.stderr)
    return 0
