"""``gaft data``: dataset helpers.

- ``gaft data index ROOT``: pair RGB and depth files with the same stem into ROOT/manifest.csv;
- ``gaft data check ROOT``: statistics of a traversal or hazard set and what will go wrong with it;
- ``gaft data import-bag BAG... --out ROOT``: ROS 1/2 bags → the Stage 1 RGB-D layout;
- ``gaft data hazard-set --bags BAG... --events events.csv --out ROOT``: bags and verified interventions →
  the Stage 2 hazard set (``--propose_from TOPIC`` writes candidate events to verify instead).
"""

from __future__ import annotations

import sys
from dataclasses import fields

from gaft.commands import Verb

HELP = "dataset helpers: index an RGB-D folder, import ROS bags (Stage 1), build a hazard set from bags (Stage 2)"


def _fail(verb: str, message: object, status: int = 1) -> int:
    print(f"gaft data {verb}: {message}", file=sys.stderr)
    return status


def _show(title: str, items: list[str], limit: int = 10) -> None:
    if not items:
        return
    print(f"{title}: {len(items)}", file=sys.stderr)
    for item in items[:limit]:
        print(f"  {item}", file=sys.stderr)
    if len(items) > limit:
        print(f"  ... and {len(items) - limit} more", file=sys.stderr)


def _build(cls, cfg):
    """The dataclass ``cls`` from the flat options the parser made of its fields."""
    return cls(**{f.name: cfg[f.name] for f in fields(cls)})


# index ------------------------------------------------------------------------------------------------


def index_arguments(parser) -> None:
    from gaft.data.index import index_folder

    parser.description = ("Pair RGB and depth files with the same path below their folders (same subfolder, same "
                          "stem) and write ROOT/manifest.csv atomically. Files left unpaired are reported.")
    parser.add_argument("root", help="traversal set folder (holds camera.json)")
    parser.add_function_arguments(index_folder, nested_key=None, skip={"root"})
    parser.add_argument("--overwrite", type=bool, default=False, help="replace an existing manifest.csv")


def index_run(cfg) -> int:
    import inspect
    from pathlib import Path

    from gaft.data.index import index_folder, write_manifest
    from gaft.data.rgbd import DEFAULT_CAMERA, MANIFEST, DatasetError

    root = Path(cfg.root)
    target = root / MANIFEST
    if target.exists() and not cfg.overwrite:
        return _fail("index", f"{target} exists; pass --overwrite true to replace it")
    options = {name: cfg[name] for name in list(inspect.signature(index_folder).parameters)[1:] if name in cfg}
    try:
        result = index_folder(root, **options)
    except DatasetError as exc:
        return _fail("index", exc)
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
        return _fail("index", "no manifest written; rename the files so that their stems are unique")
    if not result.pairs:
        return _fail("index", f"no RGB/depth pairs found below {root / cfg.rgb_dir} and {root / cfg.depth_dir}")
    by_dir = bool(cfg.sequence_from_dir)
    write_manifest(target, result.pairs, with_sequence=by_dir)
    sequences = len({s for _, _, s in result.pairs})
    print(f"wrote {target}: {len(result.pairs)} frames" + (f" in {sequences} sequence(s)" if by_dir else "")
          + f"; unpaired: {len(result.rgb_only)} RGB, {len(result.depth_only)} depth")
    if not (root / DEFAULT_CAMERA).is_file():
        print(f"note: {root / DEFAULT_CAMERA} does not exist yet; the set needs it (fx, fy, cx, cy or K, width, "
              "height, depth_scale)", file=sys.stderr)
    return 0


# import-bag -------------------------------------------------------------------------------------------


def import_arguments(parser) -> None:
    from gaft.data.bags.import_bag import BagImportConfig

    parser.description = (
        "Import ROS 1 (.bag) and ROS 2 (folder with metadata.yaml, .db3 or .mcap) bags into the Stage 1 layout: "
        "ROOT/manifest.csv (rgb,depth,sequence,timestamp; sequence = bag name), ROOT/camera.json from the "
        "CameraInfo, rgb/<bag>/ PNG or JPEG, depth/<bag>/ 16-bit PNG in millimetres. Colour and depth are paired "
        "by nearest timestamp; unpaired, duplicate and subsampled messages are counted. Every check runs before "
        "a bag's first file is written; an interrupted import resumes, and bags can be added one run at a time.")
    parser.add_argument("bags", nargs="+", help="ROS 1 .bag files or ROS 2 bag folders")
    parser.add_argument("--out", required=True, help="dataset folder (ROOT)")
    parser.add_class_arguments(BagImportConfig, nested_key=None)
    parser.add_argument("--progress", type=bool, default=True, help="show a progress bar")


def _bag_line(bag) -> str:
    c = bag.counts
    line = (f"{bag.name}: {c['frames']} frames ({bag.written} written, {bag.existing} already there"
            + (f", {sum(bag.failed.values())} failed" if bag.failed else "") + f"); {c['rgb_messages']} colour, "
            f"{c['depth_messages']} depth, {c['camera_info_messages']} camera_info messages; paired "
            f"{c['paired']}, unpaired {c['unpaired_rgb']} colour / {c['unpaired_depth']} depth")
    if c["duplicate_rgb_stamps"] or c["duplicate_depth_stamps"]:
        line += f", repeated stamps {c['duplicate_rgb_stamps']} colour / {c['duplicate_depth_stamps']} depth"
    if c["subsampled_out"]:
        line += f", {c['subsampled_out']} left out by --every/--max_hz"
    if c.get("max_pair_offset_ms") is not None:
        line += f"; largest colour-depth offset {c['max_pair_offset_ms']:g} ms"
    if bag.status != "imported":
        line += f" [{bag.status}]"
    return line


def import_run(cfg) -> int:
    from gaft.data.bags import BagError
    from gaft.data.bags.import_bag import BagImportConfig, import_bags
    from gaft.data.bags.layout import MANIFEST

    try:
        config = _build(BagImportConfig, cfg)
        result = import_bags(cfg.bags, cfg.out, config, progress=cfg.progress)
    except BagError as exc:
        return _fail("import-bag", exc)
    for bag in result.bags:
        print(_bag_line(bag))
        print(f"  camera {bag.camera}" + "".join(f"; {note}" for note in bag.notes))
        _show(f"{bag.name}: frames that could not be decoded", bag.failures)
    rate = result.written / result.seconds if result.seconds > 0 else 0.0
    print(f"wrote {result.root / MANIFEST}: {result.frames} frames in {result.sequences} sequence(s) "
          f"({', '.join(result.camera_files)}); {result.written} frames written in {result.seconds:.1f} s "
          f"({rate:.1f} frames/s, {config.workers} worker(s))")
    return 0


# hazard-set -------------------------------------------------------------------------------------------


def hazard_arguments(parser) -> None:
    from gaft.data.bags.hazard_set import HazardSetConfig, ProposeConfig

    parser.description = (
        "Build the Stage 2 hazard set from bags and a list of verified interventions (events.csv: bag,time,"
        "scenario): frames in [time - window, time - margin] are positives of the event's scenario (one sequence "
        "per event), normals are sampled every --normal_every seconds from stretches at least --gap seconds from "
        "any event. Writes OUT/manifest.csv (path,label,scenario,sequence,frame_id,timestamp) and OUT/images/, "
        "and validates the result. With --propose_from TOPIC, candidate events are written to --events instead "
        "(scenario empty), for a person to verify and name before the set is built.")
    parser.add_argument("--bags", nargs="+", required=True, help="ROS 1 .bag files or ROS 2 bag folders")
    parser.add_argument("--events", required=True,
                        help="events.csv (bag,time,scenario); with --propose_from, the file the candidates go to")
    parser.add_argument("--out", default=None, help="hazard set folder (needed unless --propose_from)")
    parser.add_class_arguments(HazardSetConfig, nested_key=None)
    parser.add_class_arguments(ProposeConfig, nested_key=None)
    parser.add_argument("--progress", type=bool, default=True, help="show a progress bar")


def hazard_run(cfg) -> int:
    from pathlib import Path

    from gaft.data.bags import BagError
    from gaft.data.bags.events import write_candidates
    from gaft.data.bags.hazard_set import MANIFEST, HazardSetConfig, ProposeConfig, build_hazard_set, propose_events

    try:
        config = _build(HazardSetConfig, cfg)
        propose = _build(ProposeConfig, cfg)
        if propose.propose_from:
            target = Path(cfg.events)
            if target.exists() and not config.overwrite:
                return _fail("hazard-set", f"{target} exists (verified events?); candidates go to a new file: pass "
                                           "another --events, or --overwrite true to replace it")
            candidates = propose_events(cfg.bags, propose, config.stamp)
            write_candidates(target, candidates)
            per_bag: dict[str, int] = {}
            for c in candidates:
                per_bag[c.bag] = per_bag.get(c.bag, 0) + 1
            print(f"wrote {target}: {len(candidates)} candidate event(s) from {propose.propose_from} ("
                  + (", ".join(f"{b}: {n}" for b, n in sorted(per_bag.items())) or "none") + ")")
            print("verify each line against the recording, delete those that were no intervention, fill in the "
                  "scenario (e.g. log, protrusion), then rerun without --propose_from")
            return 0
        if not cfg.out:
            return _fail("hazard-set", "--out is required (the hazard set folder)", 2)
        result = build_hazard_set(cfg.bags, cfg.events, cfg.out, config, progress=cfg.progress)
    except BagError as exc:
        return _fail("hazard-set", exc)
    for event in result.events:
        print(f"  {event['bag']} {event['time']} s {event['scenario']}: {event['frames']} positives "
              f"({event['sequence']}, events line {event['line']})")
    for bag in result.bags:
        print(f"  {bag['name']}: {bag['images']} images, {bag['positives']} positives, {bag['normals']} normals")
    scenarios = sorted({e["scenario"] for e in result.events})
    print(f"wrote {result.root / MANIFEST}: {result.positives} positives of {len(scenarios)} scenarios "
          f"({', '.join(scenarios)}), {result.normals} normals; {result.written} images written, {result.existing} "
          f"already there, in {result.seconds:.1f} s")
    _show("images that could not be decoded (left out)", result.failures)
    return 0


# check ------------------------------------------------------------------------------------------------


def check_arguments(parser) -> None:
    from gaft.data.check import check_dataset
    from gaft.priors.variants import GeometricPrior

    parser.description = (
        "Statistics of a data set before training. A traversal set: frames, sequences, missing files, each camera "
        "file and what is suspicious in it, and on a sample of frames the share of valid depth, the depth range, "
        "unreadable frames and the prior's failures by reason, with hints (e.g. depth in millimetres read as "
        "metres). A hazard set: validated as Stage 2 validates it, with its counts and image sizes. Exits non-zero "
        "when the set cannot be used.")
    parser.add_argument("root", help="traversal set or hazard set folder (holds manifest.csv)")
    parser.add_argument("--prior", type=GeometricPrior, default={"class_path": "gaft.priors.variants.Proximity"},
                        help="prior variant tried on the sample (class_path + init_args; default: Proximity)")
    parser.add_function_arguments(check_dataset, nested_key=None, skip={"root", "prior"})


def check_run(cfg) -> int:
    import inspect

    from gaft.data.check import check_dataset
    from gaft.data.hazard import ManifestError
    from gaft.data.rgbd import DatasetError

    options = {name: cfg[name] for name in list(inspect.signature(check_dataset).parameters)[1:] if name in cfg}
    try:
        result = check_dataset(cfg.root, **options)
    except (DatasetError, ManifestError) as exc:
        return _fail("check", exc)
    print(result.text())
    return 0 if result.ok else 1


VERBS = {
    "index": Verb("write ROOT/manifest.csv pairing RGB and depth files with the same stem", index_arguments,
                  index_run),
    "check": Verb("statistics of a traversal or hazard set before training, and what will go wrong with it",
                  check_arguments, check_run),
    "import-bag": Verb("import ROS 1/2 bags into the Stage 1 RGB-D layout (manifest, camera.json, rgb/, depth/)",
                       import_arguments, import_run),
    "hazard-set": Verb("build the Stage 2 hazard set from bags and verified interventions (or propose candidates)",
                       hazard_arguments, hazard_run),
}
