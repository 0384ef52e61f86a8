"""The dataset an import leaves in ROOT: each bag's import record, and the manifest and camera files that the
done records give together (``gaft data import-bag``; the layout is drawn in :mod:`gaft.data.bags.import_bag`)."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

from gaft.data.bags.errors import BagError
from gaft.data.bags.sync import stamp_text
from gaft.io import atomic_write, write_json

MANIFEST = "manifest.csv"
CAMERA_FILE = "camera.json"
CAMERA_DIR = "cameras"
RECORD_DIR = "import"
RECORD_FORMAT = 1
RUNNING, DONE = "running", "done"


# records -----------------------------------------------------------------------------------------------


def record_path(root: Path, name: str) -> Path:
    return root / RECORD_DIR / f"{name}.json"


def read_record(path: Path) -> dict | None:
    if not path.is_file():
        return None
    try:
        record = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise BagError(f"{path}: not a readable import record ({exc}); remove it to re-import the bag") from exc
    if not isinstance(record, dict) or record.get("format") != RECORD_FORMAT:
        raise BagError(f"{path}: not an import record of this gaft version; remove it to re-import the bag")
    return record


# the manifest ------------------------------------------------------------------------------------------


def write_layout(root: Path) -> tuple[int, int, list[str]]:
    """Write ``manifest.csv`` and the camera file(s) from every done import record in ``root`` (none: nothing).

    One ``camera.json`` when all bags share a camera; otherwise ``cameras/<bag>.json`` each and a
    ``camera`` column. Returns (frames, sequences, camera files written).
    """
    records = [r for r in (read_record(p) for p in sorted((root / RECORD_DIR).glob("*.json")))
               if r is not None and r["status"] == DONE]
    if not records:
        return 0, 0, []
    cameras = {json.dumps(r["camera"], sort_keys=True) for r in records}
    shared = len(cameras) <= 1
    written = []
    if shared:
        write_json(root / CAMERA_FILE, records[0]["camera"])
        written.append(CAMERA_FILE)
    elif not shared:
        for r in records:
            name = f"{CAMERA_DIR}/{r['name']}.json"
            write_json(root / name, r["camera"])
            written.append(name)
    buffer = io.StringIO()
    out = csv.writer(buffer, lineterminator="\n")
    out.writerow(["rgb", "depth", "sequence", "timestamp"] + ([] if shared else ["camera"]))
    rows = 0
    for r in sorted(records, key=lambda r: r["name"]):
        for _, stamp_ns, rgb, depth in sorted(r["frames"], key=lambda f: (f[1], f[0])):
            out.writerow([rgb, depth, r["name"], stamp_text(stamp_ns)]
                         + ([] if shared else [f"{CAMERA_DIR}/{r['name']}.json"]))
            rows += 1
    atomic_write(root / MANIFEST, buffer.getvalue())
    return rows, len(records), written
