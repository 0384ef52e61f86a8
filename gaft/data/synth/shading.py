"""Surface appearance of primitive hits: albedo and normal from material, texture, moss, cut ends, foliage.

Pairs and winners stay grouped by primitive, so per-primitive constants reach their pixels by
``np.repeat`` over runs (:func:`_expand`).
"""

from __future__ import annotations

import numpy as np

from gaft.data.synth.materials import CUT_HI, CUT_LO, MOSS_HI, MOSS_LO
from gaft.data.synth.primitives import Prepared
from gaft.data.synth.textures import textures

F32 = np.float32


def _runs(prim: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(value, length) of the runs of equal values in ``prim`` [n]."""
    if not len(prim):
        return prim[:0], np.zeros(0, np.int64)
    starts = np.flatnonzero(prim[1:] != prim[:-1]) + 1
    bounds = np.concatenate([[0], starts, [len(prim)]])
    return np.take(prim, bounds[:-1]), np.diff(bounds)


def _expand(table: np.ndarray, prim: np.ndarray) -> np.ndarray:
    """Per-primitive table [F, K] → per-element [F, n] for ``prim`` [n] (any order; cheapest in runs)."""
    value, length = _runs(prim)
    return np.repeat(np.take(table, value, axis=1), length, axis=1)


def shade_cones(prep: Prepared, k: np.ndarray, cap: np.ndarray, P: tuple,
                footprint: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Albedo and normal [3, n] of cone hits: bark fibres along the axis, moss, light cut faces."""
    tex = textures()
    (cx, cy, cz, wx, wy, wz, half, a, b, e1x, e1y, e1z, e2x, e2y, e2z, lo_r, lo_g, lo_b, dl_r, dl_g, dl_b,
     kf, moss, is_bark, is_cut, vertical) = _expand(prep.cone_shade, k)
    qx, qy, qz = P[0] - cx, P[1] - cy, P[2] - cz
    s = qx * wx + qy * wy + qz * wz
    px, py, pz = qx - s * wx, qy - s * wy, qz - s * wz  # perpendicular to the axis
    rb = (a + b * s) * b  # the side's normal tilts by the taper
    n = np.stack([px - rb * wx, py - rb * wy, pz - rb * wz])
    caps = np.flatnonzero(cap)
    if len(caps):
        sign = np.sign(np.take(s, caps))
        for i, wi in enumerate((wx, wy, wz)):
            n[i, caps] = sign * np.take(wi, caps)
    n /= np.maximum(np.sqrt((n * n).sum(0)), 1e-9)
    pu = px * e1x + py * e1y + pz * e1z
    pv = px * e2x + py * e2y + pz * e2z
    arc = pu + pv  # a coordinate around the axis; its foreshortening at the silhouette looks like bark
    # Per-primitive texture offsets, so neighbours do not share a pattern.
    fine = tex.fine.sample(arc * 2.0, s * 2.0 + kf * F32(0.11), footprint)
    val = np.where(is_bark > 0, tex.bark.sample(arc + kf * F32(0.37), s + kf * F32(1.7), footprint), fine)
    col = np.stack([lo_r + dl_r * val, lo_g + dl_g * val, lo_b + dl_b * val])
    cut = np.flatnonzero(cap & (is_cut > 0))
    not_cut = 1.0
    if len(cut):
        ring = 0.5 + 0.5 * np.sin(np.sqrt(np.take(pu, cut) ** 2 + np.take(pv, cut) ** 2) * 180.0)
        cval = 0.6 * np.take(fine, cut) + 0.4 * ring
        tint = np.take(prep.cone_tint, np.take(k, cut), axis=1)
        col[:, cut] = (CUT_LO[:, None] + (CUT_HI - CUT_LO)[:, None] * cval) * tint
        not_cut = np.ones(len(k), F32)
        not_cut[cut] = 0
    # Moss grows at the foot of trunks and on the upper side of logs.
    where = np.where(vertical > 0, np.clip(1.0 - (s + half) * F32(1 / 0.9), 0, 1), np.clip(n[2] * 1.4, 0, 1))
    mp = tex.patches.sample(P[0] + P[2], P[1] - P[2], footprint)
    m = np.clip((mp - 1.0 + moss) * 4, 0, 1) * where * not_cut
    for i in range(3):
        col[i] += m * (MOSS_LO[i] + (MOSS_HI[i] - MOSS_LO[i]) * fine - col[i])
    return col, n.astype(F32)


def shade_ellipsoids(prep: Prepared, k: np.ndarray, P: tuple, footprint: np.ndarray):
    """Albedo and normal [3, n] of ellipsoid hits: lichen-spotted rocks, clumpy foliage."""
    tex = textures()
    cx, cy, cz, cs, sn, rx, ry, rz, lo_r, lo_g, lo_b, dl_r, dl_g, dl_b, leaf, lichen, scale, jit = _expand(
        prep.ell_shade, k)
    qx, qy, qz = P[0] - cx, P[1] - cy, P[2] - cz
    gx = (cs * qx + sn * qy) / (rx * rx)  # gradient in the local frame, then back to the world
    gy = (cs * qy - sn * qx) / (ry * ry)
    n = np.stack([cs * gx - sn * gy, sn * gx + cs * gy, qz / (rz * rz)])
    val = tex.fine.sample((P[0] + P[2] * 0.6) * scale, (P[1] - P[2] * 0.8) * scale, footprint)
    # Foliage: broken, clumpy normals read as leaves rather than a smooth ball.
    n /= np.maximum(np.sqrt((n * n).sum(0)), 1e-9)
    jitter = (val - 0.5) * jit
    n += jitter * np.stack([np.sin(val * 40), np.cos(val * 31), np.sin(val * 23)])
    n /= np.maximum(np.sqrt((n * n).sum(0)), 1e-9)
    v2 = np.where(leaf > 0, np.clip((val - 0.25) * 1.6, 0, 1) ** 1.5, val)
    col = np.stack([lo_r + dl_r * v2, lo_g + dl_g * v2, lo_b + dl_b * v2])
    spots = np.clip((val - 0.7) * 4, 0, 1) * lichen
    col += spots * (MOSS_HI[:, None] - col)
    return col, n.astype(F32)
