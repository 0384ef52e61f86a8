"""Dense per-patch geometry targets from depth and the camera, for pretraining a backbone (docs/method.md §16).

What a ViT patch should be able to say about its piece of the scene without any label: how near it is
(inverse depth), which way its surface faces (unit normal), and how far it stands out of the ground
(signed height above the RANSAC ground plane the prior already fits, :mod:`gaft.priors.ransac`). All
three come from one preprocessed depth map [S, S] (metres, 0 invalid) and its camera, averaged over
the valid pixels of each ``patch × patch`` cell; a cell with too few valid pixels is masked out.

Channels of the target [5, h, w] (h = w = S / patch): ``inverse_depth`` (1/m), ``nx, ny, nz`` (camera
axes, facing the camera: n·p < 0) and ``height`` (metres, clipped to ``HEIGHT_RANGE``). Masks [3, h, w]:
depth, normal, height (the last is 0 everywhere when no ground plane was found).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gaft.camera import Camera
from gaft.priors.geometry import Plane, backproject, signed_height

CHANNELS = ("inverse_depth", "nx", "ny", "nz", "height")
HEIGHT_RANGE = (-0.5, 2.0)  # metres: below is a hole or a bad plane, above is canopy the robot never meets
MIN_VALID_FRAC = 0.25  # of a cell's pixels, for its target to count
# a normal is only as good as its neighbours: drop it where depth jumps by more than this fraction
MAX_RELATIVE_JUMP = 0.05


@dataclass
class GeometryTargets:
    """Per-patch targets of one frame: ``values [5, h, w]`` float32, ``masks [3, h, w]`` float32 {0, 1}."""

    values: np.ndarray
    masks: np.ndarray


def _cells(x: np.ndarray, patch: int) -> np.ndarray:
    """[..., H, W] → [..., h, w, patch·patch] (row-major cells)."""
    *lead, H, W = x.shape
    h, w = H // patch, W // patch
    x = x[..., : h * patch, : w * patch].reshape(*lead, h, patch, w, patch)
    return np.moveaxis(x, -3, -2).reshape(*lead, h, w, patch * patch)


def _cell_mean(x: np.ndarray, valid: np.ndarray, patch: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean of ``x [..., H, W]`` over the ``valid [H, W]`` pixels of each cell, and the cell mask [h, w]."""
    v = _cells(valid.astype(np.float32), patch)  # [h, w, p²]
    count = v.sum(axis=-1)  # [h, w]
    total = (_cells(np.where(valid, x, 0.0).astype(np.float32), patch) * v).sum(axis=-1)
    mean = total / np.maximum(count, 1.0)
    mask = count >= MIN_VALID_FRAC * patch * patch
    return np.where(mask, mean, 0.0).astype(np.float32), mask


def pixel_normals(depth: np.ndarray, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Unit surface normals [3, H, W] from central differences of the back-projected points, and their mask [H, W].

    A normal needs its four neighbours valid and no depth jump among them larger than ``MAX_RELATIVE_JUMP``
    of the depth (an occlusion edge has no surface). Normals face the camera (n·p < 0).
    """
    points = backproject(depth, camera)  # [H, W, 3]
    valid = depth > 0
    du = points[1:-1, 2:] - points[1:-1, :-2]  # [H-2, W-2, 3]
    dv = points[2:, 1:-1] - points[:-2, 1:-1]
    n = np.cross(du, dv)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    n = n / np.maximum(norm, 1e-12)
    centre = points[1:-1, 1:-1]
    flip = (n * centre).sum(axis=-1, keepdims=True) > 0
    n = np.where(flip, -n, n)
    d = depth[1:-1, 1:-1]
    ok = valid[1:-1, 1:-1] & valid[1:-1, 2:] & valid[1:-1, :-2] & valid[2:, 1:-1] & valid[:-2, 1:-1]
    limit = MAX_RELATIVE_JUMP * d
    for a, b in ((depth[1:-1, 2:], depth[1:-1, :-2]), (depth[2:, 1:-1], depth[:-2, 1:-1])):
        ok &= (np.abs(a - d) < limit) & (np.abs(b - d) < limit)
    ok &= norm[..., 0] > 0
    out = np.zeros((3, *depth.shape), np.float32)
    out[:, 1:-1, 1:-1] = np.moveaxis(n, -1, 0)
    mask = np.zeros(depth.shape, bool)
    mask[1:-1, 1:-1] = ok
    return out, mask


def geometry_targets(depth: np.ndarray, camera: Camera, plane: Plane | None, patch: int) -> GeometryTargets:
    """Per-patch inverse depth, normal and height of a preprocessed depth map [S, S] (see the module docstring)."""
    depth = np.ascontiguousarray(depth, dtype=np.float32)
    valid = depth > 0
    inverse = np.divide(1.0, depth, out=np.zeros_like(depth), where=valid)
    inv_cells, inv_mask = _cell_mean(inverse, valid, patch)
    normals, normal_valid = pixel_normals(depth, camera)
    n_cells, n_mask = _cell_mean(normals, normal_valid, patch)  # [3, h, w]
    length = np.linalg.norm(n_cells, axis=0)  # a patch of mixed surfaces averages to a short vector
    n_mask &= length > 0.5
    n_cells = np.where(n_mask, n_cells / np.maximum(length, 1e-6), 0.0)
    h, w = inv_cells.shape
    height_cells, height_mask = np.zeros((h, w), np.float32), np.zeros((h, w), bool)
    if plane is not None:
        height = signed_height(depth, camera, plane)  # NaN where invalid
        height = np.clip(np.nan_to_num(height, nan=0.0), *HEIGHT_RANGE)
        height_cells, height_mask = _cell_mean(height, valid, patch)
    values = np.concatenate([inv_cells[None], n_cells, height_cells[None]]).astype(np.float32)
    masks = np.stack([inv_mask, n_mask, height_mask]).astype(np.float32)
    return GeometryTargets(values, masks)


def flip_targets(values: np.ndarray, masks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Targets of the horizontally mirrored image: cells mirrored, the normal's x component negated."""
    values = values[..., ::-1].copy()
    values[1] = -values[1]
    return values, masks[..., ::-1].copy()


__all__ = ["CHANNELS", "HEIGHT_RANGE", "GeometryTargets", "flip_targets", "geometry_targets", "pixel_normals"]
