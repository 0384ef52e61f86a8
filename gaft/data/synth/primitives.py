"""Per-scene arrays of the primitives, derived once per scene: parameters, bounding boxes, shading tables."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gaft.data.synth.materials import IS_BARK, IS_CUT, MAT_HI, MAT_LO
from gaft.data.synth.scene import LEAF, ROCK, Scene

F32 = np.float32

# The corners of a box as signs of its three half-axes.
_SIGNS = np.array([[(c >> 0) & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)], F32) * 2 - 1


@dataclass
class Prepared:
    """Per-scene arrays the renderer derives once (parameters, bounding boxes, shading tables)."""

    cone_par: np.ndarray  # [9, K] cx, cy, cz, wx, wy, wz, half, a, b; radius r(s) = a + b·s
    cone_corners: np.ndarray  # [K, 8, 3]
    cone_reach: np.ndarray  # [K] bounding radius around the centre
    cone_shade: np.ndarray  # [26, K] rows listed in prepare
    cone_tint: np.ndarray  # [3, K]
    ell_par: np.ndarray  # [8, M] cx, cy, cz, cos yaw, sin yaw, rx, ry, rz
    ell_corners: np.ndarray  # [M, 8, 3]
    ell_reach: np.ndarray  # [M]
    ell_shade: np.ndarray  # [18, M] rows listed in prepare


def prepare(scene: Scene) -> Prepared:
    cached = getattr(scene, "_prepared", None)
    if cached is not None:
        return cached
    c, e = scene.cones, scene.ellipsoids
    axis = c.axis.astype(F32)
    ref = np.where(np.abs(axis[:, 2:3]) < 0.9, np.array([[0, 0, 1]], F32), np.array([[1, 0, 0]], F32))
    e1 = np.cross(axis, ref)
    e1 /= np.maximum(np.linalg.norm(e1, axis=1, keepdims=True), 1e-9)
    e2 = np.cross(axis, e1)
    rmax = np.maximum(c.r0, c.r1).astype(F32)
    half_axes = np.stack([axis * c.half[:, None], e1 * rmax[:, None], e2 * rmax[:, None]], axis=2)
    a = (0.5 * (c.r0 + c.r1)).astype(F32)
    b = ((c.r1 - c.r0) / np.maximum(2 * c.half, 1e-6)).astype(F32)
    cone_par = np.stack([*c.centre.T, *axis.T, c.half, a, b]).astype(F32)
    tint = c.tint.T.astype(F32)
    mat = c.material
    # Shading rows: 0-8 cone_par, 9-14 the texture frame across the axis (e1, e2), 15-17 tinted albedo at
    # texture value 0, 18-20 its span to value 1, 21 index (texture offset), 22 moss cover, 23 bark?,
    # 24 light cut end?, 25 standing?
    cone_shade = np.concatenate([
        cone_par, e1.T, e2.T, MAT_LO[mat].T * tint, (MAT_HI - MAT_LO)[mat].T * tint,
        np.arange(len(c), dtype=F32)[None], c.moss[None], IS_BARK[mat][None], IS_CUT[mat][None],
        (np.abs(axis[:, 2]) > 0.8)[None]]).astype(F32)
    cy, sy = np.cos(e.yaw).astype(F32), np.sin(e.yaw).astype(F32)
    rot = np.zeros((len(e), 3, 3), F32)
    rot[:, 0, 0], rot[:, 1, 0], rot[:, 0, 1], rot[:, 1, 1], rot[:, 2, 2] = cy, sy, -sy, cy, 1
    ell_axes = rot * e.radii[:, None, :]
    ell_par = np.stack([*e.centre.T, cy, sy, *e.radii.T]).astype(F32)
    emat = e.material
    leaf = emat == LEAF
    etint = e.tint.T.astype(F32)
    # Shading rows: 0-7 ell_par, 8-10 tinted albedo at 0, 11-13 its span, 14 foliage?, 15 lichen cover,
    # 16 texture scale, 17 normal jitter.
    ell_shade = np.concatenate([
        ell_par, MAT_LO[emat].T * etint, (MAT_HI - MAT_LO)[emat].T * etint, leaf[None],
        ((emat == ROCK) * e.moss)[None], np.where(leaf, 2.2, 1.0)[None], np.where(leaf, 1.6, 0.5)[None]]).astype(F32)
    prepared = Prepared(
        cone_par=cone_par, cone_corners=corners(c.centre.astype(F32), half_axes),
        cone_reach=np.sqrt(c.half**2 + rmax**2), cone_shade=np.ascontiguousarray(cone_shade),
        cone_tint=np.ascontiguousarray(tint), ell_par=ell_par, ell_corners=corners(e.centre.astype(F32), ell_axes),
        ell_reach=e.radii.max(1) if len(e) else np.zeros(0, F32), ell_shade=np.ascontiguousarray(ell_shade))
    object.__setattr__(scene, "_prepared", prepared)
    return prepared


def corners(centre: np.ndarray, half_axes: np.ndarray) -> np.ndarray:
    """Box corners [K, 8, 3] from centres [K, 3] and half-axis columns [K, 3, 3]."""
    return centre[:, None, :] + (_SIGNS[None, :, None, :] * half_axes[:, None, :, :]).sum(-1)


def scene_boxes(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """World bounding-box corners of the scene's cones [K, 8, 3] and ellipsoids [M, 8, 3]."""
    p = prepare(scene)
    return p.cone_corners, p.ell_corners
