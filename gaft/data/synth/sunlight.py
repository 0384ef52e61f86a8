"""Where sunlight reaches: a shadow map cast from the sun, and dappled light through canopy gaps."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gaft.data.synth.primitives import prepare
from gaft.data.synth.raycast import cone_hit, ellipsoid_hit, pairs
from gaft.data.synth.scene import Scene
from gaft.data.synth.textures import textures

F32 = np.float32


@dataclass
class ShadowMap:
    depth: np.ndarray  # [res, res] distance from the origin plane along -L to the first occluder
    centre: np.ndarray  # [3]
    e1: np.ndarray
    e2: np.ndarray
    L: np.ndarray
    texel: float
    lift: float


def path_shadows(scene: Scene, x0: float, x1: float, margin: float = 9.0, texel: float = 0.07,
                 max_res: int = 768) -> None:
    """Cast one shadow map for a whole sequence (the path from x0 to x1 plus ``margin``) and keep it on the scene.

    Frames of the sequence then look shadows up in it instead of casting their own.
    """
    half = ((x1 - x0) / 2 + margin) * np.sqrt(2)  # the light-plane footprint of the square around the path
    res = int(min(max_res, np.ceil(2 * half / texel)))
    smap = shadow_map(scene, np.array([(x0 + x1) / 2, 0.0, 0.0], F32), half, res)
    object.__setattr__(scene, "_shadows", smap)


def shadow_map(scene: Scene, centre: np.ndarray, half_size: float, res: int) -> ShadowMap:
    """Orthographic depth map of the primitives seen from the sun over a square of the light plane."""
    prep = prepare(scene)
    L = scene.session.sun_dir.astype(F32)
    up = np.array([0, 0, 1], F32)
    e2 = up - (up @ L) * L  # vertical trunks project along e2, which keeps their rectangles thin
    e2 /= np.linalg.norm(e2)
    e1 = np.cross(e2, L)
    centre = np.asarray(centre, F32)
    texel, lift = 2 * half_size / res, 40.0
    grid = ((np.arange(res) - (res - 1) / 2) * texel).astype(F32)
    origin = centre + lift * L
    depth = np.full(res * res, np.inf, F32)
    for box_corners, par, hit_fn in ((prep.cone_corners, prep.cone_par, cone_hit),
                                     (prep.ell_corners, prep.ell_par, ellipsoid_hit)):
        if not len(box_corners):
            continue
        rel = box_corners - centre
        ua = (rel * e1).sum(-1) / texel + (res - 1) / 2
        vb = (rel * e2).sum(-1) / texel + (res - 1) / 2
        rect = np.stack([np.floor(ua.min(1)), np.floor(vb.min(1)), np.ceil(ua.max(1)), np.ceil(vb.max(1))], 1)
        seen = (rect[:, 2] >= 0) & (rect[:, 0] <= res - 1) & (rect[:, 3] >= 0) & (rect[:, 1] <= res - 1)
        rect = np.clip(rect, 0, res - 1).astype(np.int64)
        rect[~seen] = -1
        pix, area = pairs(rect, res)
        if not len(pix):
            continue
        ga, gb = np.take(grid, pix % res), np.take(grid, pix // res)
        o = tuple(origin[i] + e1[i] * ga + e2[i] * gb for i in range(3))
        res_hit = hit_fn(o, tuple(-L), np.repeat(par, area, axis=1))
        np.minimum.at(depth, pix, res_hit[0] if isinstance(res_hit, tuple) else res_hit)
    return ShadowMap(depth.reshape(res, res), centre, e1, e2, L, texel, lift)


def sunlit(smap: ShadowMap | None, P: tuple) -> np.ndarray:
    """Fraction of sun reaching world points P (3 arrays [n]): 4-tap percentage-closer filter of the map."""
    if smap is None:
        return np.ones(np.shape(P[0]), F32)
    res = smap.depth.shape[0]
    rel = [P[i] - F32(smap.centre[i]) for i in range(3)]
    c = F32((res - 1) / 2)
    ua = (F32(smap.e1[0]) * rel[0] + F32(smap.e1[1]) * rel[1] + F32(smap.e1[2]) * rel[2]) * F32(1 / smap.texel) + c
    vb = (F32(smap.e2[0]) * rel[0] + F32(smap.e2[1]) * rel[1] + F32(smap.e2[2]) * rel[2]) * F32(1 / smap.texel) + c
    # Depth along -L, less a bias against self-shadowing.
    depth = F32(smap.lift - 0.06) - (F32(smap.L[0]) * rel[0] + F32(smap.L[1]) * rel[1] + F32(smap.L[2]) * rel[2])
    i0, j0 = np.floor(ua), np.floor(vb)
    fu, fv = ua - i0, vb - j0
    inside = (i0 >= 0) & (j0 >= 0) & (i0 < res - 1) & (j0 < res - 1)
    i0 = np.clip(i0, 0, res - 2).astype(np.int32)
    base = np.clip(j0, 0, res - 2).astype(np.int32)
    base *= np.int32(res)
    base += i0
    flat = smap.depth.ravel()
    lit = ((np.take(flat, base) >= depth) * (1 - fu) + (np.take(flat, base + 1) >= depth) * fu) * (1 - fv)
    base += np.int32(res)
    lit += ((np.take(flat, base) >= depth) * (1 - fu) + (np.take(flat, base + 1) >= depth) * fu) * fv
    return np.where(inside, lit, F32(1)).astype(F32)


def dapple(scene: Scene, P: tuple) -> np.ndarray:
    """Sunlight let through by canopy gaps, projected along the sun onto points P (3 arrays [n])."""
    ses, tex = scene.session, textures()
    L = ses.sun_dir
    lz = max(float(L[2]), 0.2)
    gap = tex.patches.sample((P[0] - P[2] * F32(L[0] / lz)) * F32(0.45) + F32(50.0),
                             (P[1] - P[2] * F32(L[1] / lz)) * F32(0.45) + F32(20.0))
    return np.clip((gap - F32(1.0 - ses.canopy)) * F32(1 / 0.08) + F32(0.5), 0, 1)
