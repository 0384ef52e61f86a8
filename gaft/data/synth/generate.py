"""Write both synthetic corpora to a folder: frames, manifests, cameras, ground truth, previews, synth.json."""

from __future__ import annotations

import csv
import io
import json
import multiprocessing as mp
import os
import shutil
import time
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from gaft.data.synth.corpus import (
    DEPTH_SCALE,
    HAZARD_CAMERA,
    TRAVERSAL_CAMERA,
    SequenceSpec,
    build_tables,
    hazard_counts,
    hazard_plan,
    pretrain_plan,
    render_sequence,
    traversal_plan,
    write_png,
)
from gaft.io import atomic_write

VERSION = 2  # 2: the faster renderer (same scenes, different bytes); resuming a version-1 folder is refused
PRESETS = {
    "paper": {"traversal_frames": 3000, "scale": 1.0},
    "small": {"traversal_frames": 300, "scale": 0.2},
    "tiny": {"traversal_frames": 24, "scale": 0.06},
    # the label-free RGB-D corpus of `gaft pretrain` (docs/method.md §16): its own scenes, no hazard set
    "pretrain": {"traversal_frames": 480, "scale": 0.2, "corpus": "pretrain"},
    "pretrain_tiny": {"traversal_frames": 24, "scale": 0.06, "corpus": "pretrain"},
}
TRAVERSAL_HEADER = ("rgb", "depth", "sequence")
GROUND_TRUTH_HEADER = ("rgb", "sequence", "height", "pitch", "roll", "nx", "ny", "nz", "offset")
HAZARD_HEADER = ("path", "label", "scenario", "sequence", "frame_id")
BOXES_HEADER = ("frame_id", "x0", "y0", "x1", "y1")
_PENDING = ".synth_pending.json"
_OURS = ("traversal", "hazard", "synth.json", "traversal_preview.png", "hazard_preview.png", _PENDING)


def settings_for(preset: str = "tiny", seed: int = 0, scale: float | None = None,
                 traversal_frames: int | None = None) -> dict:
    """The settings that determine every output byte (what resuming and refusing compare)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; expected one of {', '.join(PRESETS)}")
    base = PRESETS[preset]
    settings = {"preset": preset, "seed": int(seed), "scale": float(base["scale"] if scale is None else scale),
                "traversal_frames": int(base["traversal_frames"] if traversal_frames is None else traversal_frames),
                "version": VERSION}
    if "corpus" in base:  # only the pretraining presets carry it, so the benchmark's settings are unchanged
        settings["corpus"] = base["corpus"]
    return settings


def plan(settings: dict) -> list[SequenceSpec]:
    """All sequences to render, traversal first, then the hazard runs and normal traversals (none for pretraining)."""
    if settings.get("corpus") == "pretrain":
        return pretrain_plan(settings["traversal_frames"])
    return traversal_plan(settings["traversal_frames"]) + hazard_plan(settings["scale"], settings["seed"])


def counts(settings: dict) -> dict:
    """Frame counts of each corpus (without rendering), as recorded in synth.json."""
    seqs = plan(settings)
    trav = [s for s in seqs if s.corpus in ("traversal", "pretrain")]
    if settings.get("corpus") == "pretrain":
        return {"traversal": {"frames": sum(s.n_frames for s in trav), "sequences": len(trav)}}
    hz = hazard_counts(settings["scale"])
    for name in ("log", "protrusion"):
        hz[name]["frames_per_run"] = [s.n_frames for s in seqs if s.kind == name]
    return {"traversal": {"frames": sum(s.n_frames for s in trav), "sequences": len(trav)}, "hazard": hz}


def _csv_text(header, rows) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(rows)
    return buf.getvalue()


def _prepare_out(out: Path, settings: dict, overwrite: bool) -> dict | None:
    """Check the folder; returns the finished synth.json when it already holds this exact dataset."""
    done, pending = out / "synth.json", out / _PENDING
    if out.exists() and any(out.iterdir()):
        if done.exists():
            meta = json.loads(done.read_text())
            if {k: meta.get(k) for k in settings} == settings and not overwrite:
                return meta
        elif pending.exists() and json.loads(pending.read_text()) == settings and not overwrite:
            return None  # resume an interrupted run of the same settings
        if not overwrite:
            found = done if done.exists() else pending if pending.exists() else None
            what = (f"it holds a synthetic dataset with other settings ({found})" if found
                    else "it is not empty and holds no synthetic dataset")
            raise FileExistsError(f"refusing to write into {out}: {what}; pass --overwrite (overwrite=True) "
                                  f"to replace it")
        for name in _OURS:
            p = out / name
            if p.is_dir():
                shutil.rmtree(p)
            elif p.exists():
                p.unlink()
    return None


def _worker(args) -> tuple[SequenceSpec, dict]:
    out, spec, seed = args
    return spec, render_sequence(out, spec, seed)


def generate(out_dir: str | os.PathLike,
             preset: Literal["paper", "small", "tiny", "pretrain", "pretrain_tiny"] = "small", seed: int = 0,
             scale: float | None = None, workers: int = 1, preview: int = 0, progress: bool = True,
             traversal_frames: int | None = None, overwrite: bool = False) -> dict:
    """Generate the synthetic forest benchmark into ``out_dir`` and return its synth.json content.

    An interrupted run with the same settings resumes; a folder holding anything else is refused unless
    ``overwrite``.

    Args:
        out_dir: output folder (created; must be empty or hold this dataset).
        preset: ``paper`` (3,000 traversal frames + the paper's hazard counts), ``small`` (the demo),
            ``tiny`` (unit tests), or ``pretrain`` / ``pretrain_tiny``: the RGB-D pretraining corpus of
            ``gaft pretrain`` alone (its own scenes, no hazard set); see ``PRESETS``.
        seed: dataset seed.
        scale: factor on the paper's hazard counts (default: the preset's).
        workers: worker processes.
        preview: write contact sheets of this many frames per corpus (0: none).
        progress: show a progress bar.
        traversal_frames: number of traversal frames (default: the preset's).
        overwrite: replace a dataset with other settings (or other content) in ``out_dir``.
    """
    settings = settings_for(preset, seed, scale, traversal_frames)
    out = Path(out_dir)
    finished = _prepare_out(out, settings, overwrite)
    if finished is not None:
        if preview:
            write_previews(out, preview)
        return finished
    pretrain = settings.get("corpus") == "pretrain"
    for sub in ("traversal/rgb", "traversal/depth") + (() if pretrain else ("hazard/images",)):
        (out / sub).mkdir(parents=True, exist_ok=True)
    atomic_write(out / _PENDING, json.dumps(settings, indent=2))

    specs = plan(settings)
    total = sum(s.n_frames for s in specs)
    # Long sequences first so the pool's last tasks are short.
    order = sorted(specs, key=lambda s: -s.n_frames)
    tasks = [(str(out), s, settings["seed"]) for s in order]
    results: dict[SequenceSpec, dict] = {}
    start = time.perf_counter()
    bar = _progress(progress)
    with bar:
        task = bar.add_task(f"synth {preset}", total=total) if bar is not None else None
        if workers <= 1:
            iterator = map(_worker, tasks)
            pool = None
        else:
            build_tables()  # before forking, so workers share the tables instead of each building them
            pool = mp.get_context("spawn" if os.name == "nt" else "fork").Pool(workers)
            iterator = pool.imap_unordered(_worker, tasks)
        try:
            for spec, rows in iterator:
                results[spec] = rows
                if bar is not None:
                    bar.advance(task, spec.n_frames)
        finally:
            if pool is not None:
                pool.close()
                pool.join()
    elapsed = time.perf_counter() - start

    _write_tables(out, specs, results)
    meta = dict(settings)
    meta["counts"] = counts(settings)
    meta["cameras"] = {"traversal": _camera_json(TRAVERSAL_CAMERA, depth=True)}
    if not pretrain:
        meta["cameras"]["hazard"] = _camera_json(HAZARD_CAMERA)
    meta["elapsed_s"] = round(elapsed, 2)
    meta["frames_per_s"] = round(total / max(elapsed, 1e-9), 2)
    atomic_write(out / "synth.json", json.dumps(meta, indent=2))
    (out / _PENDING).unlink(missing_ok=True)
    if preview:
        write_previews(out, preview)
    return meta


def _progress(enabled: bool):
    if not enabled:
        return _NullBar()
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("frames"),
                    TimeRemainingColumn())


class _NullBar:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def add_task(self, *args, **kwargs):
        return None

    def advance(self, *args, **kwargs):
        pass


def _camera_json(cam, depth: bool = False) -> dict:
    data = cam.as_json()
    if depth:
        data.update({"depth_scale": DEPTH_SCALE, "depth_max": None})
    return data


def _write_tables(out: Path, specs: list[SequenceSpec], results: dict) -> None:
    trav = [results[s] for s in specs if s.corpus in ("traversal", "pretrain")]
    haz = [results[s] for s in specs if s.corpus == "hazard"]
    t = out / "traversal"
    atomic_write(t / "manifest.csv", _csv_text(TRAVERSAL_HEADER, [r for res in trav for r in res["manifest"]]))
    atomic_write(t / "ground_truth.csv",
                 _csv_text(GROUND_TRUTH_HEADER, [r for res in trav for r in res["ground_truth"]]))
    atomic_write(t / "camera.json", json.dumps(_camera_json(TRAVERSAL_CAMERA, depth=True), indent=2))
    if not haz:  # a pretraining corpus: RGB-D only
        return
    h = out / "hazard"
    atomic_write(h / "manifest.csv", _csv_text(HAZARD_HEADER, [r for res in haz for r in res["manifest"]]))
    atomic_write(h / "boxes.csv", _csv_text(BOXES_HEADER, [r for res in haz for r in res["boxes"]]))
    atomic_write(h / "camera.json", json.dumps(_camera_json(HAZARD_CAMERA), indent=2))


# --------------------------------------------------------------------------------------------- previews


def _read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _pick(n_items: int, n: int) -> list[int]:
    return sorted({int(i) for i in np.linspace(0, n_items - 1, min(n, n_items))}) if n_items else []


def _label(tile: np.ndarray, text: str, colour=(255, 255, 255)) -> None:
    (w, h), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)
    cv2.rectangle(tile, (2, 3), (10 + w, 9 + h), (0, 0, 0), -1)
    cv2.putText(tile, text, (6, 6 + h), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1, cv2.LINE_AA)


def _sheet(tiles: list[np.ndarray], columns: int) -> np.ndarray:
    h, w = tiles[0].shape[:2]
    rows = -(-len(tiles) // columns)
    sheet = np.zeros((rows * h, columns * w, 3), np.uint8)
    for k, tile in enumerate(tiles):
        r, c = divmod(k, columns)
        sheet[r * h:(r + 1) * h, c * w:(c + 1) * w] = tile
    return sheet


def write_previews(out: str | os.PathLike, n: int, tile_width: int = 240) -> dict[str, Path]:
    """Contact sheets: ``traversal_preview.png`` (RGB beside coloured depth) and ``hazard_preview.png``."""
    out = Path(out)
    th = tile_width * 3 // 4
    written = {}
    trav = _read_csv(out / "traversal" / "manifest.csv")
    tiles = []
    for i in _pick(len(trav), n):
        row = trav[i]
        rgb = cv2.imread(str(out / "traversal" / row["rgb"]))
        rgb = cv2.resize(rgb, (tile_width, th), interpolation=cv2.INTER_AREA)
        depth = cv2.imread(str(out / "traversal" / row["depth"]), cv2.IMREAD_UNCHANGED).astype(np.float32)
        scaled = np.clip(depth * (DEPTH_SCALE * 255 / 6.0), 0, 255).astype(np.uint8)
        coloured = cv2.applyColorMap(255 - scaled, cv2.COLORMAP_TURBO)
        coloured[depth == 0] = 0
        coloured = cv2.resize(coloured, (tile_width, th), interpolation=cv2.INTER_NEAREST)
        _label(rgb, row["rgb"].split("/")[-1][:-4])
        tiles += [rgb, coloured]
    if tiles:
        path = out / "traversal_preview.png"
        write_png(path, _sheet(tiles, 4))
        written["traversal"] = path
    if not (out / "hazard" / "manifest.csv").is_file():
        return written
    haz = _read_csv(out / "hazard" / "manifest.csv")
    boxes = {r["frame_id"]: r for r in _read_csv(out / "hazard" / "boxes.csv")}
    # Show both scenarios and normals: a third of the tiles each.
    groups = [[r for r in haz if r["scenario"] == s] for s in ("log", "protrusion", "")]
    chosen = []
    for k, group in enumerate(groups):
        share = n // 3 + (1 if k < n % 3 else 0)
        chosen += [group[i] for i in _pick(len(group), share)]
    tiles = []
    for row in chosen:
        img = cv2.imread(str(out / "hazard" / row["path"]))
        sx = tile_width / img.shape[1]
        img = cv2.resize(img, (tile_width, th), interpolation=cv2.INTER_AREA)
        box = boxes.get(row["frame_id"])
        if box is not None:
            x0, y0, x1, y1 = (int(round(float(box[k]) * sx)) for k in ("x0", "y0", "x1", "y1"))
            cv2.rectangle(img, (x0, y0), (x1, y1), (0, 0, 255), 1)
        name = row["scenario"] or "normal"
        colour = (80, 200, 255) if row["label"] == "1" else (255, 255, 255)
        _label(img, f"{name} {row['frame_id'].split('_f')[-1]}", colour)
        tiles.append(img)
    if tiles:
        path = out / "hazard_preview.png"
        write_png(path, _sheet(tiles, 4))
        written["hazard"] = path
    return written
