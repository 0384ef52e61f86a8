"""Vectorised NumPy ray caster for the synthetic forest.

One frame:

1. The ground heightfield is intersected on a coarse grid of rays (every 4th pixel; plane start, then
   regula falsi on the height function) and everything smooth about the ground (inverse depth,
   shading, shadow, fog, mip level, sky colour) is bilinearly upsampled. Inverse depth of a plane is
   affine in pixel coordinates, so on the planar corridor the upsampled depth is exact.
2. Every primitive is projected to a pixel rectangle (its bounding box clipped at the near plane).
   Primitives go near to far in a few batches; the (pixel, primitive) pairs of a batch whose pixel
   already holds something nearer than the primitive's box are dropped, the rest are intersected in
   one pass, and a z-buffer (``np.minimum.at``) keeps the nearest hit.
3. Full-resolution work is the leaf-litter lookup of the ground and the shading of the pixels each
   primitive won (compact index arrays, never a masked pass over the image). Sun shadows come from an
   orthographic shadow map cast once per sequence from the sun; dappled canopy light, sky, haze,
   exposure and a filmic tone curve finish the picture.

Performance notes (they decide how the code is written): arrays are float32 and component-first
([3, N]); per-element gathers use ``np.take`` (several times faster than fancy indexing) and per-primitive
constants reach their pixels by ``np.repeat`` over runs, because pairs and winners stay grouped by
primitive; 3×3 rotations of long arrays are written out, since a BLAS product would wake its thread pool
and spend more CPU than the arithmetic.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from gaft.data.synth.scene import BARK, LEAF, LOG, LOG_LIGHT, ROCK, STUMP, TWIG, Pose, Scene
from gaft.data.synth.textures import textures

F32 = np.float32
NEAR = 0.05  # metres: nothing is closer to a camera than this
FAR = 60.0  # metres: the ground beyond is haze
RANGE = 40.0  # metres: primitives beyond are culled
COARSE = 4  # ground grid step in pixels

# Albedo (linear RGB) at texture value 0 and 1, per material; row 0 is unused (the ground has its own).
MAT_LO = np.array([
    [0, 0, 0], [0.030, 0.024, 0.018], [0.045, 0.032, 0.022], [0.30, 0.26, 0.20], [0.050, 0.034, 0.022],
    [0.012, 0.009, 0.007], [0.10, 0.10, 0.095], [0.012, 0.035, 0.008], [0.06, 0.04, 0.025],
], F32)
MAT_HI = np.array([
    [0, 0, 0], [0.13, 0.11, 0.09], [0.17, 0.13, 0.09], [0.62, 0.56, 0.46], [0.17, 0.12, 0.08],
    [0.055, 0.040, 0.028], [0.30, 0.29, 0.26], [0.07, 0.15, 0.035], [0.20, 0.14, 0.09],
], F32)
CUT_LO = np.array([0.30, 0.21, 0.12], F32)  # sawn/broken end of a log or stump
CUT_HI = np.array([0.52, 0.40, 0.25], F32)
MOSS_LO = np.array([0.030, 0.060, 0.012], F32)
MOSS_HI = np.array([0.10, 0.17, 0.035], F32)
TRAIL = np.array([0.060, 0.042, 0.028], F32)  # trodden soil on the path
CANOPY = np.array([0.02, 0.035, 0.015], F32)  # foliage seen against the sky
IS_CUT = np.isin(np.arange(len(MAT_LO)), (LOG, LOG_LIGHT, STUMP))  # materials with a light sawn end
IS_BARK = np.isin(np.arange(len(MAT_LO)), (BARK, LOG, LOG_LIGHT, STUMP, TWIG))

# The corners of a box as signs of its three half-axes, and its 12 edges as pairs of corner indices.
_SIGNS = np.array([[(c >> 0) & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)], F32) * 2 - 1
_EDGES = np.array([(a, a | (1 << k)) for a in range(8) for k in range(3) if not a & (1 << k)])


@dataclass(frozen=True)
class CameraModel:
    """Pinhole camera with OpenCV axes; pixel centres at integer coordinates."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        if self.width % COARSE or self.height % COARSE:
            raise ValueError(f"image size {self.width}x{self.height} must be a multiple of {COARSE}")

    def as_json(self) -> dict:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, "width": self.width,
                "height": self.height}


@lru_cache(maxsize=4)
def _camera_rays(cam: CameraModel) -> np.ndarray:
    """[2, H*W] float32 camera-frame directions (x, y) with z = 1, so a ray parameter is the z-depth."""
    u, v = np.meshgrid(np.arange(cam.width, dtype=F32), np.arange(cam.height, dtype=F32))
    return np.stack([(u.ravel() - cam.cx) / cam.fx, (v.ravel() - cam.cy) / cam.fy]).astype(F32)


@lru_cache(maxsize=4)
def _coarse_rays(cam: CameraModel) -> np.ndarray:
    """[3, h*w] rays of the coarse grid u = 4i - 2.5 (one cell beyond each border), see :func:`_upsample`."""
    gu = np.arange(cam.width // COARSE + 2, dtype=F32) * COARSE - (COARSE / 2 + 0.5)
    gv = np.arange(cam.height // COARSE + 2, dtype=F32) * COARSE - (COARSE / 2 + 0.5)
    u, v = np.meshgrid(gu, gv)
    return np.stack([(u.ravel() - cam.cx) / cam.fx, (v.ravel() - cam.cy) / cam.fy, np.ones(u.size, F32)])


def _upsample(coarse: np.ndarray, cam: CameraModel) -> np.ndarray:
    """Exact bilinear interpolation of a coarse-grid field [h*w] to every pixel → [H, W] (a view)."""
    h, w = cam.height // COARSE + 2, cam.width // COARSE + 2
    big = cv2.resize(np.asarray(coarse, F32).reshape(h, w), (w * COARSE, h * COARSE), interpolation=cv2.INTER_LINEAR)
    return big[COARSE:COARSE + cam.height, COARSE:COARSE + cam.width]


@lru_cache(maxsize=8)
def _vignette(cam: CameraModel, coarse: bool = False) -> np.ndarray:
    """Lens falloff [H*W] (or on the coarse grid [h*w]): cos⁴-like in the ray's angle."""
    d = _coarse_rays(cam) if coarse else _camera_rays(cam)
    return (1.0 / (1.0 + 0.35 * (d[0] ** 2 + d[1] ** 2)) ** 2).astype(F32)


@lru_cache(maxsize=1)
def _tone_lut() -> np.ndarray:
    """Linear exposure-scaled radiance (quantised to 1/1024) → 8-bit sRGB through a soft filmic shoulder."""
    x = np.arange(4096, dtype=np.float64) / 1024.0
    y = 1.0 - np.exp(-1.6 * x)
    y = np.where(y <= 0.0031308, 12.92 * y, 1.055 * np.power(y, 1 / 2.4) - 0.055)
    return np.clip(np.round(y * 255.0), 0, 255).astype(np.uint8)


@lru_cache(maxsize=1)
def _grain() -> np.ndarray:
    """Sensor grain [2048, 2048] int16 in 1/1024 units, in 2×2 blocks; frames read random windows of it."""
    rng = np.random.default_rng(7)
    half = np.round(rng.normal(0.0, 1.0, (1024, 1024)) * 3).astype(np.int16)
    return np.ascontiguousarray(half.repeat(2, 0).repeat(2, 1))


def render_tables() -> None:
    """Build the renderer's process-wide tables (textures, grain, tone curve) ahead of the first frame."""
    textures()
    _grain()
    _tone_lut()


def _rotate(m: np.ndarray, x, y, z) -> tuple:
    """``m @ (x, y, z)`` for a 3×3 ``m`` and component arrays (or scalars), written out in float32."""
    m = np.asarray(m, F32)
    return tuple(m[i, 0] * x + m[i, 1] * y + m[i, 2] * z for i in range(3))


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


# ------------------------------------------------------------------------------------ scene preparation


@dataclass
class _Prepared:
    """Per-scene arrays the renderer derives once (parameters, bounding boxes, shading tables)."""

    cone_par: np.ndarray  # [9, K] cx, cy, cz, wx, wy, wz, half, a, b; radius r(s) = a + b·s
    cone_corners: np.ndarray  # [K, 8, 3]
    cone_reach: np.ndarray  # [K] bounding radius around the centre
    cone_shade: np.ndarray  # [26, K] rows listed in _prepare
    cone_tint: np.ndarray  # [3, K]
    ell_par: np.ndarray  # [8, M] cx, cy, cz, cos yaw, sin yaw, rx, ry, rz
    ell_corners: np.ndarray  # [M, 8, 3]
    ell_reach: np.ndarray  # [M]
    ell_shade: np.ndarray  # [18, M] rows listed in _prepare


def _prepare(scene: Scene) -> _Prepared:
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
    prepared = _Prepared(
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
    p = _prepare(scene)
    return p.cone_corners, p.ell_corners


# --------------------------------------------------------------------------------------------- culling


def project_boxes(box_corners: np.ndarray, cam: CameraModel, pose: Pose, with_depth: bool = False):
    """Pixel rectangles [K, 4] (x0, y0, x1, y1 inclusive) of boxes clipped at the near plane; -1 if unseen.

    ``with_depth`` also returns each box's smallest camera z [K] (a lower bound of its hits' depth).
    """
    rel = (box_corners - pose.centre.astype(F32)).astype(F32)
    pc = np.stack(_rotate(pose.rot.T, rel[..., 0], rel[..., 1], rel[..., 2]), -1)  # [K, 8, 3] camera frame
    a, b = pc[:, _EDGES[:, 0]], pc[:, _EDGES[:, 1]]  # [K, 12, 3]
    za, zb = a[..., 2], b[..., 2]
    crosses = (za - NEAR) * (zb - NEAR) < 0
    f = np.where(crosses, (NEAR - za) / np.where(crosses, zb - za, 1.0), 0.0)
    pts = np.concatenate([pc, a + f[..., None] * (b - a)], 1)  # [K, 20, 3]
    ok = np.concatenate([pc[..., 2] >= NEAR, crosses], 1)
    z = np.maximum(pts[..., 2], NEAR)
    u = cam.fx * pts[..., 0] / z + cam.cx
    v = cam.fy * pts[..., 1] / z + cam.cy
    big = 1e9
    umin, umax = np.where(ok, u, big).min(1), np.where(ok, u, -big).max(1)
    vmin, vmax = np.where(ok, v, big).min(1), np.where(ok, v, -big).max(1)
    seen = ok.any(1) & (umax >= 0) & (umin <= cam.width - 1) & (vmax >= 0) & (vmin <= cam.height - 1)
    rect = np.stack([np.floor(np.clip(umin, 0, cam.width - 1)), np.floor(np.clip(vmin, 0, cam.height - 1)),
                     np.ceil(np.clip(umax, 0, cam.width - 1)), np.ceil(np.clip(vmax, 0, cam.height - 1))], 1)
    rect = rect.astype(np.int64)
    rect[~seen] = -1
    if with_depth:
        return rect, np.maximum(pc[..., 2].min(1), NEAR)
    return rect


def _pairs(rect: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
    """All (pixel, primitive) pairs of the rectangles [K, 4] → pixel index per pair [P] int32, area [K].

    Pairs are ordered by primitive, then row, then column, so per-primitive constants expand with
    ``np.repeat(c, area)``. Built row by row: no integer division per pair.
    """
    seen = rect[:, 0] >= 0
    w = np.where(seen, rect[:, 2] - rect[:, 0] + 1, 0).astype(np.int32)
    h = np.where(seen, rect[:, 3] - rect[:, 1] + 1, 0).astype(np.int32)
    row_w = np.repeat(w, h)  # [R]
    row_y = np.arange(int(h.sum()), dtype=np.int32) - np.repeat((np.cumsum(h) - h - rect[:, 1]).astype(np.int32), h)
    row_start = row_y * np.int32(width) + np.repeat(rect[:, 0].astype(np.int32), h)
    # Pixel = its row's first pixel + its column offset, i.e. (running pair index) - (row's first pair) + row_start.
    pix = np.arange(int(row_w.sum()), dtype=np.int32)
    pix += np.repeat(row_start - (np.cumsum(row_w) - row_w).astype(np.int32), row_w)
    return pix, w * h


def _counts(mask: np.ndarray, area: np.ndarray) -> np.ndarray:
    """Pairs per primitive [K] that pass ``mask`` [P] (pairs grouped by primitive, every area ≥ 1)."""
    return np.add.reduceat(mask.view(np.int8), np.cumsum(area) - area, dtype=np.int64)


# ------------------------------------------------------------------------------------------ intersection


def _cone_hit(o, d, par):
    """Nearest t of rays o + t·d with capped cones; o, d: 3-tuples of [P] arrays or scalars. inf = miss.

    ``par``: cone parameters (cx, cy, cz, wx, wy, wz, half, a, b) per ray, radius r(s) = a + b·s.
    """
    cx, cy, cz, wx, wy, wz, half, a, b = par
    qx, qy, qz = o[0] - cx, o[1] - cy, o[2] - cz
    dx, dy, dz = d
    qw = qx * wx + qy * wy + qz * wz
    dw = dx * wx + dy * wy + dz * wz
    qq = qx * qx + qy * qy + qz * qz
    qd = qx * dx + qy * dy + qz * dz
    dd = dx * dx + dy * dy + dz * dz
    rs = a + b * qw
    A = dd - dw * dw * (1 + b * b)
    B = qd - qw * dw - b * dw * rs
    C = qq - qw * qw - rs * rs
    disc = B * B - A * C
    good = (disc > 0) & (A > 1e-6)
    t_side = (-B - np.sqrt(np.maximum(disc, 0))) / np.where(good, A, 1)
    good &= (np.abs(qw + t_side * dw) <= half) & (t_side > NEAR)
    t = np.where(good, t_side, np.inf).astype(F32)
    # Only the cap facing the ray can be its entry point.
    sc = -half * np.sign(dw)
    t_cap = (sc - qw) / np.where(dw == 0, 1e-9, dw)
    rc = a + b * sc
    cap = (t_cap > NEAR) & (qq + 2 * t_cap * qd + t_cap * t_cap * dd - sc * sc <= rc * rc) & (t_cap < t)
    return np.where(cap, t_cap, t).astype(F32), cap


def _ellipsoid_hit(o, d, par):
    """Nearest t of rays with yawed ellipsoids; ``par`` = (cx, cy, cz, cos, sin, rx, ry, rz) per ray."""
    cx, cy, cz, cs, sn, rx, ry, rz = par
    qx, qy, qz = o[0] - cx, o[1] - cy, o[2] - cz
    lx, ly, lz = (cs * qx + sn * qy) / rx, (cs * qy - sn * qx) / ry, qz / rz
    ex, ey, ez = (cs * d[0] + sn * d[1]) / rx, (cs * d[1] - sn * d[0]) / ry, d[2] / rz
    A = ex * ex + ey * ey + ez * ez
    B = lx * ex + ly * ey + lz * ez
    C = lx * lx + ly * ly + lz * lz - 1
    disc = B * B - A * C
    t = (-B - np.sqrt(np.maximum(disc, 0))) / A
    return np.where((disc > 0) & (t > NEAR), t, np.inf).astype(F32)


def _ground_hit(ground, origin: np.ndarray, D: np.ndarray, samples: int = 7, refine: int = 3) -> np.ndarray:
    """t of rays [3, n] from one origin with the heightfield (inf = miss).

    A ray from a camera inside the flat corridor that meets the corridor plane inside the corridor stays
    in it all the way (the corridor is convex), so that plane hit is exact. Other rays march: the ground
    lies between the planes ±(Σ amplitudes) around the mean plane; go from the entry of the upper plane
    to the exit of the lower one, take the first sign change of the height above the ground, then refine
    it by regula falsi.
    """
    ox, oy, oz = (F32(v) for v in origin)
    dx, dy, dz = D
    denom = dz - F32(ground.gx) * dx - F32(ground.gy) * dy
    down = denom < -1e-5
    safe = np.where(down, denom, F32(-1))
    base = F32(ground.gx) * ox + F32(ground.gy) * oy - oz
    t_plane = base / safe
    planar = down & (np.abs(oy + t_plane * dy) <= F32(ground.flat)) & (t_plane > NEAR) & (t_plane < FAR)
    if abs(oy) > ground.flat or base >= 0:  # camera outside the corridor or under the plane: march every ray
        planar[:] = False
    out = np.where(planar, t_plane, F32(np.inf)).astype(F32)
    rest = np.flatnonzero(down & ~planar)
    if not len(rest):
        return out
    dx, dy, dz, safe = (np.take(a, rest) for a in (dx, dy, dz, safe))
    top = F32(np.abs(ground.amp).sum() + 1e-3)
    t_in = np.clip((base + top) / safe, NEAR, FAR)
    t_out = np.clip((base - top) / safe, NEAR, FAR)

    def above(t):
        return oz + t * dz - ground.elevation(ox + t * dx, oy + t * dy)

    n = len(rest)
    steps = np.linspace(0, 1, samples, dtype=F32)[:, None]
    ts = t_in + steps * (t_out - t_in)  # [S, n]
    f = above(ts)
    below = f <= 0
    first = np.argmax(below, 0)
    found = below.any(0) & (first > 0)
    flat = np.arange(n) + np.maximum(first, 1) * n  # [n] index of (first, column) in the [S, n] arrays
    a, b = np.take(ts, flat - n), np.take(ts, flat)
    fa, fb = np.take(f, flat - n), np.take(f, flat)
    for _ in range(refine):
        t_new = np.where(fa - fb > 1e-9, a + fa * (b - a) / np.maximum(fa - fb, 1e-9), 0.5 * (a + b))
        fn = above(t_new)
        hit = fn <= 0
        b, fb = np.where(hit, t_new, b), np.where(hit, fn, fb)
        a, fa = np.where(hit, a, t_new), np.where(hit, fa, fn)
    t = np.where(np.abs(fa) < np.abs(fb), a, b)  # the bracket end nearer the surface
    out[rest] = np.where(found & (t < FAR), t, np.inf)
    return out


def _batches(rect: np.ndarray, zmin: np.ndarray, n_batches: int = 3) -> list[np.ndarray]:
    """Visible primitives sorted near to far, cut into batches of about equal pixel area."""
    vis = np.flatnonzero(rect[:, 0] >= 0)
    vis = vis[np.argsort(zmin[vis], kind="stable")]
    area = (rect[vis, 2] - rect[vis, 0] + 1) * (rect[vis, 3] - rect[vis, 1] + 1)
    edges = np.searchsorted(np.cumsum(area), np.linspace(0, area.sum(), n_batches + 1)[1:-1])
    return [b for b in np.split(vis, edges) if len(b)]


def _survivors(t: np.ndarray, rect: np.ndarray, zmin: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Pairs of visible rectangles whose pixel is not already covered by something nearer than the primitive.

    Returns (pairs per primitive [K], pixel index [P]), pairs grouped by primitive.
    """
    pix, area = _pairs(rect, width)
    keep = np.take(t, pix) > np.repeat(zmin.astype(F32), area)
    return _counts(keep, area), np.compress(keep, pix)


class _Winners:
    """Z-buffer hits of one primitive kind, batch by batch: (pix, prim, t, cap) arrays in primitive runs."""

    def __init__(self) -> None:
        self.parts: list[tuple] = []

    def add(self, t: np.ndarray, pix, prim, tp, cap=None) -> None:
        """Keep the pairs that beat the z-buffer ``t`` [N] and write them into it."""
        idx = np.flatnonzero(tp < np.take(t, pix))
        pix, tp = np.take(pix, idx), np.take(tp, idx)
        np.minimum.at(t, pix, tp)
        self.parts.append((pix, np.take(prim, idx), tp, None if cap is None else np.take(cap, idx)))

    def final(self, t: np.ndarray):
        """(pix, prim, t, cap) of the pairs that are the nearest hit of their pixel, or None."""
        if not self.parts:
            return None
        cols = [np.concatenate([p[i] for p in self.parts]) if self.parts[0][i] is not None else None for i in range(4)]
        idx = np.flatnonzero(cols[2] == np.take(t, cols[0]))
        return tuple(None if c is None else np.take(c, idx) for c in cols)


def _project_visible(box_corners: np.ndarray, c: tuple, reach: np.ndarray, cam: CameraModel,
                     pose: Pose) -> tuple[np.ndarray, np.ndarray]:
    """:func:`project_boxes` for the primitives whose bounding sphere (camera-frame centre ``c``, radius
    ``reach``) meets the view frustum within ``RANGE``; the others get rect -1 without being projected."""
    x, y, z = c
    reach = np.asarray(reach, F32)
    keep = (z > NEAR - reach) & (np.sqrt(x * x + y * y + z * z) - reach <= RANGE)
    for lo, hi, coord in ((-cam.cx / cam.fx, (cam.width - 1 - cam.cx) / cam.fx, x),
                          (-cam.cy / cam.fy, (cam.height - 1 - cam.cy) / cam.fy, y)):
        # Signed distances to the side planes coord = lo·z and coord = hi·z, positive inside.
        keep &= (coord - lo * z) / np.sqrt(1 + lo * lo) > -reach
        keep &= (hi * z - coord) / np.sqrt(1 + hi * hi) > -reach
    rect = np.full((len(reach), 4), -1, np.int64)
    zmin = np.full(len(reach), np.inf, F32)
    idx = np.flatnonzero(keep)
    if len(idx):
        rect[idx], zmin[idx] = project_boxes(box_corners[idx], cam, pose, with_depth=True)
    return rect, zmin


def _cast_camera(scene: Scene, cam: CameraModel, pose: Pose, t0: np.ndarray) -> tuple[np.ndarray, dict]:
    """Z-buffer the primitives over the ground depth ``t0`` [N] for the pinhole camera.

    Works in camera coordinates, where every ray starts at 0 with direction (u', v', 1): all terms that
    depend only on the primitive are folded into per-primitive constants, and a pair costs a few dozen
    flops on its pixel coordinates. Primitives go near to far in batches; a pair whose pixel already
    holds a hit nearer than the primitive's box is dropped before any intersection maths (occlusion
    culling by the z-buffer). Returns (t [N], winners {kind: (pix, prim, t, cap)}), kind 1 = cone,
    2 = ellipsoid; winners are grouped by primitive.
    """
    prep = _prepare(scene)
    rot, centre = pose.rot.astype(F32), pose.centre.astype(F32)
    rays = _camera_rays(cam)
    t = t0.copy()
    winners = {}
    cones, ell = scene.cones, scene.ellipsoids
    if len(cones):
        cx, cy, cz, wx, wy, wz, half, a, b = prep.cone_par
        c = _rotate(rot.T, cx - centre[0], cy - centre[1], cz - centre[2])  # [K] each, camera frame
        rect, zmin = _project_visible(prep.cone_corners, c, prep.cone_reach, cam, pose)
        w = _rotate(rot.T, wx, wy, wz)
        qw = -(c[0] * w[0] + c[1] * w[1] + c[2] * w[2])  # the camera's coordinate along each axis
        qq = c[0] * c[0] + c[1] * c[1] + c[2] * c[2]
        rs = a + b * qw
        side = np.stack([*w, *c, qw, qw + b * rs, qq - qw * qw - rs * rs, half, 1 + b * b]).astype(F32)  # [11, K]
        capped = np.stack([qw, qq, half, a, b]).astype(F32)  # [5, K]
        # Caps can be entered first only by a camera outside the cone's slab. A trunk is a stack of
        # collinear segments: its inner caps are covered by the neighbouring segment and its ends lie
        # in the ground or high above the camera, so bark segments never need them.
        needs_cap = (np.abs(qw) > half) & (cones.material != BARK)
        found = _Winners()
        for batch in _batches(rect, zmin):
            counts, pix = _survivors(t, rect[batch], zmin[batch], cam.width)
            if not len(pix):
                continue
            pwx, pwy, pwz, pcx, pcy, pcz, pqw, kappa, pc, phalf, onepb2 = np.repeat(side[:, batch], counts, axis=1)
            u, v = np.take(rays[0], pix), np.take(rays[1], pix)
            dw = u * pwx + v * pwy + pwz
            qdn = u * pcx + v * pcy + pcz  # minus q·d
            dd = u * u + v * v + 1
            A = dd - dw * dw * onepb2
            B = -qdn - dw * kappa
            disc = B * B - A * pc
            good = (disc > 0) & (A > 1e-6)
            tp = (-B - np.sqrt(np.maximum(disc, 0))) / np.where(good, A, 1)
            good &= (np.abs(pqw + tp * dw) <= phalf) & (tp > NEAR)
            tp = np.where(good, tp, np.inf).astype(F32)
            cap = np.zeros(len(pix), bool)
            cap_prims = needs_cap[batch]
            if cap_prims.any():
                sl = np.flatnonzero(np.repeat(cap_prims, counts))
                sqw, sqq, shalf, sa, sb = np.repeat(capped[:, batch[cap_prims]], counts[cap_prims], axis=1)
                dws = np.take(dw, sl)
                sc = -shalf * np.sign(dws)
                tc = (sc - sqw) / np.where(dws == 0, 1e-9, dws)
                rc = sa + sb * sc
                perp2 = sqq - 2 * tc * np.take(qdn, sl) + tc * tc * np.take(dd, sl) - sc * sc
                hit_cap = (tc > NEAR) & (perp2 <= rc * rc) & (tc < np.take(tp, sl))
                cap[sl] = hit_cap
                tp[sl] = np.where(hit_cap, tc, np.take(tp, sl))
            found.add(t, pix, np.repeat(batch.astype(np.int32), counts), tp, cap)
        winners[1] = found
    if len(ell):
        ecx, ecy, ecz, cs, sn, rx, ry, rz = prep.ell_par
        e_cam = _rotate(rot.T, ecx - centre[0], ecy - centre[1], ecz - centre[2])
        rect, zmin = _project_visible(prep.ell_corners, e_cam, prep.ell_reach, cam, pose)
        zero, one = np.zeros_like(cs), np.ones_like(cs)
        yaw_t = np.stack([np.stack([cs, sn, zero], 1), np.stack([-sn, cs, zero], 1),
                          np.stack([zero, zero, one], 1)], 1)  # [M, 3, 3] world → local
        scale = np.stack([rx, ry, rz], 1)[:, :, None]
        M = (yaw_t[:, :, :, None] * rot[None, None]).sum(2) / scale  # [M, 3, 3] camera direction → scaled local
        lo = -(yaw_t * (np.stack([ecx, ecy, ecz], 1) - centre)[:, None, :]).sum(2) / scale[..., 0]
        par = np.concatenate([M.reshape(-1, 9), lo, (lo * lo).sum(1, keepdims=True) - 1], 1).T.astype(F32)
        found = _Winners()
        for batch in _batches(rect, zmin, 2):
            counts, pix = _survivors(t, rect[batch], zmin[batch], cam.width)
            if not len(pix):
                continue
            m00, m01, m02, m10, m11, m12, m20, m21, m22, lx, ly, lz, pc = np.repeat(par[:, batch], counts, axis=1)
            u, v = np.take(rays[0], pix), np.take(rays[1], pix)
            ex, ey, ez = u * m00 + v * m01 + m02, u * m10 + v * m11 + m12, u * m20 + v * m21 + m22
            A = ex * ex + ey * ey + ez * ez
            B = lx * ex + ly * ey + lz * ez
            disc = B * B - A * pc
            tp = (-B - np.sqrt(np.maximum(disc, 0))) / A
            tp = np.where((disc > 0) & (tp > NEAR), tp, np.inf).astype(F32)
            found.add(t, pix, np.repeat(batch.astype(np.int32), counts), tp)
        winners[2] = found
    return t, {k: w for k, f in winners.items() if (w := f.final(t)) is not None}


# ---------------------------------------------------------------------------------------------- shadows


@dataclass
class _ShadowMap:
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
    smap = _shadow_map(scene, np.array([(x0 + x1) / 2, 0.0, 0.0], F32), half, res)
    object.__setattr__(scene, "_shadows", smap)


def _shadow_map(scene: Scene, centre: np.ndarray, half_size: float, res: int) -> _ShadowMap:
    """Orthographic depth map of the primitives seen from the sun over a square of the light plane."""
    prep = _prepare(scene)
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
    for box_corners, par, hit_fn in ((prep.cone_corners, prep.cone_par, _cone_hit),
                                     (prep.ell_corners, prep.ell_par, _ellipsoid_hit)):
        if not len(box_corners):
            continue
        rel = box_corners - centre
        ua = (rel * e1).sum(-1) / texel + (res - 1) / 2
        vb = (rel * e2).sum(-1) / texel + (res - 1) / 2
        rect = np.stack([np.floor(ua.min(1)), np.floor(vb.min(1)), np.ceil(ua.max(1)), np.ceil(vb.max(1))], 1)
        seen = (rect[:, 2] >= 0) & (rect[:, 0] <= res - 1) & (rect[:, 3] >= 0) & (rect[:, 1] <= res - 1)
        rect = np.clip(rect, 0, res - 1).astype(np.int64)
        rect[~seen] = -1
        pix, area = _pairs(rect, res)
        if not len(pix):
            continue
        ga, gb = np.take(grid, pix % res), np.take(grid, pix // res)
        o = tuple(origin[i] + e1[i] * ga + e2[i] * gb for i in range(3))
        res_hit = hit_fn(o, tuple(-L), np.repeat(par, area, axis=1))
        np.minimum.at(depth, pix, res_hit[0] if isinstance(res_hit, tuple) else res_hit)
    return _ShadowMap(depth.reshape(res, res), centre, e1, e2, L, texel, lift)


def _sunlit(smap: _ShadowMap | None, P: tuple) -> np.ndarray:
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


def _dapple(scene: Scene, P: tuple) -> np.ndarray:
    """Sunlight let through by canopy gaps, projected along the sun onto points P (3 arrays [n])."""
    ses, tex = scene.session, textures()
    L = ses.sun_dir
    lz = max(float(L[2]), 0.2)
    gap = tex.patches.sample((P[0] - P[2] * F32(L[0] / lz)) * F32(0.45) + F32(50.0),
                             (P[1] - P[2] * F32(L[1] / lz)) * F32(0.45) + F32(20.0))
    return np.clip((gap - F32(1.0 - ses.canopy)) * F32(1 / 0.08) + F32(0.5), 0, 1)


# ------------------------------------------------------------------------------------------- rendering


def render(scene: Scene, cam: CameraModel, pose: Pose, rng: np.random.Generator, shadows: bool = True,
           bgr: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render one frame → (colour uint8 [H, W, 3], z-depth float32 [H, W] (inf = sky), kind int8 [H, W]).

    The colour image is in RGB order, or BGR (OpenCV's, ready for ``cv2.imencode``) when ``bgr``.
    ``kind``: 0 ground or sky, 1 cone primitive, 2 ellipsoid primitive.
    """
    tex, ses = textures(), scene.session
    prep = _prepare(scene)
    H, W, N = cam.height, cam.width, cam.height * cam.width
    rot = pose.rot.astype(F32)
    origin = pose.centre.astype(F32)
    smap = None
    if shadows and (len(scene.cones) or len(scene.ellipsoids)):
        smap = getattr(scene, "_shadows", None)
        if smap is None:  # no map for the sequence: cast one over the 16 m square ahead of the camera
            fwd = pose.rot[:, 2].astype(F32).copy()
            fwd[2] = 0
            fwd /= max(float(np.linalg.norm(fwd)), 1e-6)
            smap = _shadow_map(scene, pose.centre + fwd * 7.0, 8.0, 256)
    haze = ses.haze_rgb.astype(F32)
    sun_dir = ses.sun_dir.astype(F32)

    # Ground and sky on the coarse grid.
    cr = _coarse_rays(cam)
    Dc = np.stack(_rotate(rot, cr[0], cr[1], cr[2]))
    tc = _ground_hit(scene.ground, origin, Dc)
    hit = np.isfinite(tc)
    ttc = np.where(hit, tc, F32(FAR))
    Pc = tuple(origin[i] + ttc * Dc[i] for i in range(3))
    _, hx, hy = scene.ground.height(Pc[0], Pc[1])
    inv = 1 / np.sqrt(hx * hx + hy * hy + 1)
    nc = (-hx * inv, -hy * inv, inv)  # ground normal
    dnorm = np.sqrt((Dc * Dc).sum(0))
    slant = np.maximum(np.abs(nc[0] * Dc[0] + nc[1] * Dc[1] + nc[2] * Dc[2]) / dnorm, 0.15)
    level = np.log2(np.maximum(ttc / (F32(cam.fx) * slant * F32(tex.litter.texel)), 1.0))
    ndl = np.maximum(sun_dir[0] * nc[0] + sun_dir[1] * nc[1] + sun_dir[2] * nc[2], 0)
    sun_c = ndl * _sunlit(smap, Pc) * _dapple(scene, Pc)
    fog_c = 1 - np.exp(-ttc * dnorm / F32(ses.haze_dist))
    patch = tex.patches.sample(Pc[0] * F32(0.7) + F32(13.0), Pc[1] * F32(0.7))
    moss_c = np.clip((patch - 0.62) * 5, 0, 1) * F32(0.8)
    trail_c = np.clip(1.0 - np.abs(Pc[1]) / 0.5, 0, 1) * np.clip(patch * 1.6 - 0.2, 0, 1) * F32(0.55)
    elev = np.clip(Dc[2] / dnorm, -0.2, 1.0)
    leaves = tex.patches.sample(Dc[0] / dnorm / (elev + 0.35) * 14.0, Dc[1] / dnorm / (elev + 0.35) * 14.0)
    opening = np.clip((leaves - (1.0 - ses.canopy * 0.9)) / 0.15, 0, 1)
    low = np.clip(1 - elev * 4, 0, 1)  # near the horizon the forest fades into haze
    # The ground's colour is affine in its litter texel (r, g, b): moss and trail mix it with constants and
    # with its own green and red, then light, fog, vignetting, exposure and white balance scale it and haze
    # adds to it. All the coefficients are smooth, so they are built on the coarse grid and each pixel costs
    # a few multiply-adds: plane_i = Σ_c coef_ic · litter_c + const_i. Sky cells have zero coefficients and
    # the sky as constant (its edge blends over one cell). Planes hold tone-curve units.
    sun_rgb, amb_rgb = ses.sun_rgb.astype(F32), ses.ambient_rgb.astype(F32)
    exposure = [F32(ses.exposure * 1024 * ses.tint[i]) for i in range(3)]  # linear → tone-curve units
    vig_c = _vignette(cam, coarse=True)
    amb_c = 0.55 + 0.45 * nc[2]
    coef_c, const_c = [], []  # per channel: {litter channel: [h*w]}, [h*w]
    for i in range(3):
        sky = (CANOPY[i] * (0.6 + leaves) * (1 - opening) + F32(ses.sky_rgb[i]) * opening) * (1 - low) + haze[i] * low
        scale = vig_c * exposure[i]
        gain = np.where(hit, (sun_rgb[i] * sun_c + amb_rgb[i] * amb_c) * (1 - fog_c), 0) * scale
        # col = litter_i + moss·(MOSS_LO + ΔMOSS·2.5·litter_g − litter_i), then
        # col += trail·(TRAIL·(0.7 + 2.4·litter_r) − col), then col·gain + haze (or sky)
        kept = gain * (1 - trail_c)
        coef = {i: kept * (1 - moss_c)}
        coef[1] = coef.get(1, 0) + kept * moss_c * F32(2.5 * (MOSS_HI[i] - MOSS_LO[i]))
        coef[0] = coef.get(0, 0) + gain * trail_c * F32(2.4 * TRAIL[i])
        coef_c.append(coef)
        const_c.append(kept * moss_c * MOSS_LO[i] + gain * trail_c * F32(0.7 * TRAIL[i])
                       + np.where(hit, haze[i] * fog_c, sky) * scale)
    inv_t = np.where(hit, 1 / ttc, 0)

    # Full-resolution ground depth, then the primitives on top of it. Upsampled fields are [H, W] views.
    w_up = _upsample(inv_t, cam)
    ground = w_up > F32(1 / FAR)
    t_ground = np.where(ground, 1 / np.maximum(w_up, F32(1 / FAR)), F32(np.inf)).astype(F32).ravel()
    t, winners = _cast_camera(scene, cam, pose, t_ground)

    # Ground colour everywhere (cheaper than gathering the ground pixels).
    rays = _camera_rays(cam)
    tg = np.where(ground.ravel(), t_ground, F32(FAR))
    gx = origin[0] + tg * (rot[0, 0] * rays[0] + rot[0, 1] * rays[1] + rot[0, 2])
    gy = origin[1] + tg * (rot[1, 0] * rays[0] + rot[1, 1] * rays[1] + rot[1, 2])
    litter = tex.litter.sample(gx, gy, level=_upsample(level, cam)).reshape(3, H, W)
    planes = []
    for coef, const in zip(coef_c, const_c):
        plane = _upsample(const, cam) + litter[0] * _upsample(coef[0], cam)
        for c in (1, 2):
            if c in coef:
                plane += litter[c] * _upsample(coef[c], cam)
        planes.append(plane.ravel())

    kind = np.zeros(N, np.int8)
    vignette = _vignette(cam)
    for k, (pix, prim, tp, cap) in winners.items():
        kind[pix] = k
        u, v = np.take(rays[0], pix), np.take(rays[1], pix)
        Dp = _rotate(rot, u, v, F32(1))
        P = tuple(origin[i] + tp * Dp[i] for i in range(3))
        footprint = tp * F32(1 / cam.fx)
        albedo, normal = (_shade_cones(prep, prim, cap, P, footprint) if k == 1
                          else _shade_ellipsoids(prep, prim, P, footprint))
        sun = np.maximum(sun_dir[0] * normal[0] + sun_dir[1] * normal[1] + sun_dir[2] * normal[2], 0)
        sun *= _sunlit(smap, P)
        sun *= _dapple(scene, P)
        amb = 0.55 + 0.45 * normal[2]
        clear = np.exp(-tp * np.sqrt(u * u + v * v + 1) * F32(1 / ses.haze_dist))  # 1 - fog over the ray's length
        vig = np.take(vignette, pix)
        for i in range(3):
            value = albedo[i] * (sun_rgb[i] * sun + amb_rgb[i] * amb)
            value *= clear
            value += haze[i] * (1 - clear)
            value *= vig * exposure[i]
            np.put(planes[i], pix, value)

    # Sensor grain (2×2 blocks), then the tone curve.
    gy0, gx0 = (2 * int(v) for v in rng.integers(0, 1024 - max(H, W) // 2, 2))
    grain = _grain()[gy0:gy0 + H, gx0:gx0 + W]
    lut = _tone_lut()
    channels = []
    for plane in planes:
        q = plane.reshape(H, W)
        q += grain
        channels.append(np.take(lut, q.astype(np.int32), mode="clip"))
    colour = cv2.merge(channels[::-1] if bgr else channels)
    return colour, t.reshape(H, W), kind.reshape(H, W)


def _shade_cones(prep: _Prepared, k: np.ndarray, cap: np.ndarray, P: tuple,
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


def _shade_ellipsoids(prep: _Prepared, k: np.ndarray, P: tuple, footprint: np.ndarray):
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
