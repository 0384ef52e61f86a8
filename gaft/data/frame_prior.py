"""Frame → prior: read an RGB-D frame, run the shared preprocessing, then a prior variant (docs/method.md §3, §4).

:func:`compute_frame_prior` is the one path from a frame of a :class:`TraversalSet` to M* and W_valid;
the Stage 1 loader workers call it, and so does :func:`gaft.data.prior_job.compute_priors`, the resumable
job behind ``gaft prior``. :func:`frame_inputs` and :func:`input_change` fingerprint what a frame's prior
is computed from, so that a cached prior whose files changed is noticed.
"""

from __future__ import annotations

import numpy as np

from gaft.camera import Camera
from gaft.data.preprocess import Preprocessed, preprocess
from gaft.data.rgbd import TraversalSet
from gaft.io import file_sha256
from gaft.priors.variants import GeometricPrior, PriorResult


def compute_prior(prior: GeometricPrior, rgb: np.ndarray | None, depth: np.ndarray, camera: Camera,
                  frame_id: str, size: int = 224, crop: int = 448) -> tuple[Preprocessed, PriorResult]:
    """Shared preprocessing (crop, resize, camera) then the prior.

    ``rgb``: [H, W, 3] uint8 or None; ``depth``: [H, W] float32 metres, 0 invalid (as the readers return it);
    ``camera`` of the full-size images. Returns the preprocessed frame and M* at ``size``.
    """
    pre = preprocess(rgb, depth, camera, size=size, crop=crop)
    return pre, prior(pre.depth, pre.camera, frame_id)


def compute_frame_prior(dataset: TraversalSet, index: int, prior: GeometricPrior, size: int,
                        crop: int) -> tuple[Preprocessed, PriorResult]:
    """Frame ``index`` of ``dataset`` read (RGB and depth), preprocessed to ``size`` and its prior computed.

    Raises :class:`FrameError` when the frame's files cannot be read; a frame whose prior fails is a
    result with ``failure`` set, not an error.
    """
    frame = dataset.frame(index)
    return compute_prior(prior, frame.rgb, frame.depth, frame.camera, dataset.frame_ids[index], size=size,
                         crop=crop)


def frame_inputs(dataset: TraversalSet, index: int, cameras: dict[str, str]) -> dict:
    """Fingerprint of what frame ``index``'s prior is computed from: its depth file (path, size, mtime_ns,
    sha256) and its camera file (path, sha256; ``cameras`` maps each camera file to its sha256).

    Raises ``OSError`` when the depth file cannot be read.
    """
    files = dataset.files(index)
    path = dataset.root / files["depth"]
    stat = path.stat()
    return {"depth": files["depth"], "size": stat.st_size, "mtime_ns": stat.st_mtime_ns, "sha256": file_sha256(path),
            "camera": files["camera"], "camera_sha256": cameras.get(files["camera"])}


def input_change(recorded: dict, dataset: TraversalSet, index: int,
                 cameras: dict[str, str]) -> tuple[str | None, dict | None]:
    """``(what changed, None)`` when frame ``index``'s inputs differ from the fingerprint ``recorded``;
    ``(None, refreshed)`` when only the depth file's mtime moved (same size and sha256: a copy), with the
    fingerprint to record instead; ``(None, None)`` when nothing changed.

    Size and mtime_ns decide without reading the file; only a file with a new mtime and the same size
    is hashed.
    """
    files = dataset.files(index)
    for key in ("depth", "camera"):
        if recorded.get(key) != files[key]:
            return f"its {key} file is now {files[key]!r}, it was {recorded.get(key)!r}", None
    if recorded.get("camera_sha256") != cameras.get(files["camera"]):
        return f"camera file {dataset.root / files['camera']} has changed", None
    path = dataset.root / files["depth"]
    try:
        stat = path.stat()
    except OSError:
        return f"depth file {path} no longer exists", None
    if stat.st_size != recorded.get("size"):
        return f"depth file {path} has changed ({recorded.get('size')} bytes then, {stat.st_size} now)", None
    if stat.st_mtime_ns == recorded.get("mtime_ns"):
        return None, None
    if file_sha256(path) != recorded.get("sha256"):
        return f"depth file {path} has changed (rewritten with other content)", None
    return None, {**recorded, "mtime_ns": stat.st_mtime_ns}
