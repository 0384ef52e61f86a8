"""On-disk cache of priors written by ``gaft prior`` and read by Stage 1 loaders.

``DIR/prior.json`` records what made the cache (prior name and parameters, preprocessing); one
``DIR/<frame id>.npz`` per frame holds float32 ``prior`` (M*) and ``valid`` (W_valid), both
[size, size], and ``failure`` ('' or the reason the frame's prior is invalid). Files are written
atomically, so an interrupted run never leaves a half-written frame.
"""

from __future__ import annotations

import io
import json
import os
from pathlib import Path

import numpy as np

from gaft.io import atomic_write

PRIOR_JSON = "prior.json"
SUMMARY_JSON = "summary.json"
CACHE_FORMAT = 1


def cache_record(params: dict, size: int = 224, crop: int = 448) -> dict:
    """What identifies a cache: prior parameters and the preprocessing that fed them."""
    return {"format": CACHE_FORMAT, "prior": dict(params), "preprocess": {"size": int(size), "crop": int(crop)}}


def read_record(out_dir: str | os.PathLike) -> dict | None:
    path = Path(out_dir) / PRIOR_JSON
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path} is not a readable prior record: {exc}") from exc


def prior_file(out_dir: str | os.PathLike, frame_id: str) -> Path:
    return Path(out_dir) / f"{frame_id}.npz"


def write_prior(out_dir: str | os.PathLike, frame_id: str, prior: np.ndarray, valid: np.ndarray,
                failure: str | None = None) -> Path:
    """Write one frame's ``prior`` and ``valid`` ([S, S] float32) atomically; returns the path."""
    buffer = io.BytesIO()
    np.savez_compressed(buffer, prior=np.asarray(prior, dtype=np.float32), valid=np.asarray(valid, dtype=np.float32),
                        failure=np.array(failure or ""))
    path = prior_file(out_dir, frame_id)
    atomic_write(path, buffer.getvalue())
    return path


def read_prior(out_dir: str | os.PathLike, frame_id: str, size: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(prior, valid), each [S, S] float32, of one frame; a clear error names the file when it is missing or bad."""
    path = prior_file(out_dir, frame_id)
    if not path.is_file():
        raise FileNotFoundError(f"prior file {path} does not exist (run 'gaft prior --out {out_dir}')")
    try:
        with np.load(path, allow_pickle=False) as data:
            prior, valid = data["prior"], data["valid"]
    except (OSError, ValueError, KeyError) as exc:
        raise ValueError(f"prior file {path} is not readable: {exc}") from exc
    if prior.shape != valid.shape or prior.ndim != 2 or (size is not None and prior.shape != (size, size)):
        raise ValueError(f"prior file {path}: expected prior and valid of shape {(size, size)}, got "
                         f"{prior.shape} and {valid.shape}")
    return prior.astype(np.float32, copy=False), valid.astype(np.float32, copy=False)
