"""Ray casting of the synthetic forest: camera rays, the ground heightfield, box culling, ray-primitive hits.

Every camera ray starts at the camera centre with direction (u', v', 1) in the camera frame, so a ray
parameter is the z-depth. The ground is intersected on a coarse grid of rays (every ``COARSE``-th
pixel; plane start, then regula falsi on the height function) and upsampled. Primitives are projected
to pixel rectangles (their bounding box clipped at the near plane), go near to far in a few batches,
and a z-buffer (``np.minimum.at``) keeps the nearest hit; pairs whose pixel already holds something
nearer than the primitive's box are dropped before any intersection maths.
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

from gaft.camera import Camera
from gaft.data.synth.primitives import Prepared, prepare
from gaft.data.synth.scene import BARK, Pose, Scene

F32 = np.float32
NEAR = 0.05  # metres: nothing is closer to a camera than this
FAR = 60.0  # metres: the ground beyond is haze
RANGE = 40.0  # metres: primitives beyond are culled
COARSE = 4  # ground grid step in pixels

# The 12 edges of a box as pairs of corner indices (corners numbered as in primitives.corners).
_EDGES = np.array([(a, a | (1 << k)) for a in range(8) for k in range(3) if not a & (1 << k)])


def check_grid(cam: Camera) -> None:
    """The coarse ground grid needs an image size that is a multiple of ``COARSE``."""
    if cam.width % COARSE or cam.height % COARSE:
        raise ValueError(f"image size {cam.width}x{cam.height} must be a multiple of {COARSE}")


@lru_cache(maxsize=4)
def camera_rays(cam: Camera) -> np.ndarray:
    """[2, H*W] float32 camera-frame directions (x, y) with z = 1, so a ray parameter is the z-depth."""
    u, v = np.meshgrid(np.arange(cam.width, dtype=F32), np.arange(cam.height, dtype=F32))
    return np.stack([(u.ravel() - cam.cx) / cam.fx, (v.ravel() - cam.cy) / cam.fy]).astype(F32)


@lru_cache(maxsize=4)
def coarse_rays(cam: Camera) -> np.ndarray:
    """[3, h*w] rays of the coarse grid u = 4i - 2.5 (one cell beyond each border), see :func:`upsample`."""
    gu = np.arange(cam.width // COARSE + 2, dtype=F32) * COARSE - (COARSE / 2 + 0.5)
    gv = np.arange(cam.height // COARSE + 2, dtype=F32) * COARSE - (COARSE / 2 + 0.5)
    u, v = np.meshgrid(gu, gv)
    return np.stack([(u.ravel() - cam.cx) / cam.fx, (v.ravel() - cam.cy) / cam.fy, np.ones(u.size, F32)])


def upsample(coarse: np.ndarray, cam: Camera) -> np.ndarray:
    """Exact bilinear interpolation of a coarse-grid field [h*w] to every pixel → [H, W] (a view)."""
    h, w = cam.height // COARSE + 2, cam.width // COARSE + 2
    big = cv2.resize(np.asarray(coarse, F32).reshape(h, w), (w * COARSE, h * COARSE), interpolation=cv2.INTER_LINEAR)
    return big[COARSE:COARSE + cam.height, COARSE:COARSE + cam.width]


def rotate(m: np.ndarray, x, y, z) -> tuple:
    """``m @ (x, y, z)`` for a 3×3 ``m`` and component arrays (or scalars), written out in float32."""
    m = np.asarray(m, F32)
    return tuple(m[i, 0] * x + m[i, 1] * y + m[i, 2] * z for i in range(3))


def project_boxes(box_corners: np.ndarray, cam: Camera, pose: Pose, with_depth: bool = False):
    """Pixel rectangles [K, 4] (x0, y0, x1, y1 inclusive) of boxes clipped at the near plane; -1 if unseen.

    ``with_depth`` also returns each box's smallest camera z [K] (a lower bound of its hits' depth).
    """
    rel = (box_corners - pose.centre.astype(F32)).astype(F32)
    pc = np.stack(rotate(pose.rot.T, rel[..., 0], rel[..., 1], rel[..., 2]), -1)  # [K, 8, 3] camera frame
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


def pairs(rect: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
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


def cone_hit(o, d, par):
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


def ellipsoid_hit(o, d, par):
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


def ground_hit(ground, origin: np.ndarray, D: np.ndarray, samples: int = 7, refine: int = 3) -> np.ndarray:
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
    pix, area = pairs(rect, width)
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


def _project_visible(box_corners: np.ndarray, c: tuple, reach: np.ndarray, cam: Camera,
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


def cast_camera(scene: Scene, cam: Camera, pose: Pose, t0: np.ndarray) -> tuple[np.ndarray, dict]:
    """Z-buffer the primitives over the ground depth ``t0`` [N] for the pinhole camera.

    Works in camera coordinates, where every ray starts at 0 with direction (u', v', 1): all terms that
    depend only on the primitive are folded into per-primitive constants, and a pair costs a few dozen
    flops on its pixel coordinates. Primitives go near to far in batches; a pair whose pixel already
    holds a hit nearer than the primitive's box is dropped before any intersection maths (occlusion
    culling by the z-buffer). Returns (t [N], winners {kind: (pix, prim, t, cap)}), kind 1 = cone,
    2 = ellipsoid; winners are grouped by primitive.
    """
    prep = prepare(scene)
    rot, centre = pose.rot.astype(F32), pose.centre.astype(F32)
    rays = camera_rays(cam)
    t = t0.copy()
    winners = {}
    if len(scene.cones):
        rect, zmin, hits = _cone_pass(prep, scene.cones.material, rot, centre, cam, pose)
        winners[1] = _zbuffer(t, rect, zmin, 3, cam.width, rays, hits)
    if len(scene.ellipsoids):
        rect, zmin, hits = _ellipsoid_pass(prep, rot, centre, cam, pose)
        winners[2] = _zbuffer(t, rect, zmin, 2, cam.width, rays, hits)
    return t, {k: w for k, f in winners.items() if (w := f.final(t)) is not None}


def _zbuffer(t: np.ndarray, rect: np.ndarray, zmin: np.ndarray, n_batches: int, width: int, rays: np.ndarray,
             hits) -> _Winners:
    """Z-buffer one primitive kind into ``t`` [N], near to far in batches, culling occluded pairs first.

    ``hits(batch, counts, pix, u, v)`` → (t [P], cap [P] or None) intersects the surviving pairs.
    """
    found = _Winners()
    for batch in _batches(rect, zmin, n_batches):
        counts, pix = _survivors(t, rect[batch], zmin[batch], width)
        if not len(pix):
            continue
        u, v = np.take(rays[0], pix), np.take(rays[1], pix)
        tp, cap = hits(batch, counts, pix, u, v)
        found.add(t, pix, np.repeat(batch.astype(np.int32), counts), tp, cap)
    return found


def _cone_pass(prep: Prepared, material: np.ndarray, rot: np.ndarray, centre: np.ndarray, cam: Camera, pose: Pose):
    """Camera-frame constants of the capped cones → (rect [K, 4], zmin [K], hits), ``hits`` as in :func:`_zbuffer`."""
    cx, cy, cz, wx, wy, wz, half, a, b = prep.cone_par
    c = rotate(rot.T, cx - centre[0], cy - centre[1], cz - centre[2])  # [K] each, camera frame
    rect, zmin = _project_visible(prep.cone_corners, c, prep.cone_reach, cam, pose)
    w = rotate(rot.T, wx, wy, wz)
    qw = -(c[0] * w[0] + c[1] * w[1] + c[2] * w[2])  # the camera's coordinate along each axis
    qq = c[0] * c[0] + c[1] * c[1] + c[2] * c[2]
    rs = a + b * qw
    side = np.stack([*w, *c, qw, qw + b * rs, qq - qw * qw - rs * rs, half, 1 + b * b]).astype(F32)  # [11, K]
    capped = np.stack([qw, qq, half, a, b]).astype(F32)  # [5, K]
    # Caps can be entered first only by a camera outside the cone's slab. A trunk is a stack of
    # collinear segments: its inner caps are covered by the neighbouring segment and its ends lie
    # in the ground or high above the camera, so bark segments never need them.
    needs_cap = (np.abs(qw) > half) & (material != BARK)

    def hits(batch, counts, pix, u, v):
        pwx, pwy, pwz, pcx, pcy, pcz, pqw, kappa, pc, phalf, onepb2 = np.repeat(side[:, batch], counts, axis=1)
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
            _cone_caps(capped[:, batch[cap_prims]], counts, cap_prims, dw, qdn, dd, tp, cap)
        return tp, cap

    return rect, zmin, hits


def _cone_caps(capped: np.ndarray, counts: np.ndarray, cap_prims: np.ndarray, dw: np.ndarray, qdn: np.ndarray,
               dd: np.ndarray, tp: np.ndarray, cap: np.ndarray) -> None:
    """Let the facing cap of the cones ``cap_prims`` (of the batch) win where the ray enters through it:
    updates the side hits ``tp`` [P] and the flags ``cap`` [P] in place. ``capped``: their [5, k] constants."""
    sl = np.flatnonzero(np.repeat(cap_prims, counts))
    sqw, sqq, shalf, sa, sb = np.repeat(capped, counts[cap_prims], axis=1)
    dws = np.take(dw, sl)
    sc = -shalf * np.sign(dws)
    tc = (sc - sqw) / np.where(dws == 0, 1e-9, dws)
    rc = sa + sb * sc
    perp2 = sqq - 2 * tc * np.take(qdn, sl) + tc * tc * np.take(dd, sl) - sc * sc
    hit_cap = (tc > NEAR) & (perp2 <= rc * rc) & (tc < np.take(tp, sl))
    cap[sl] = hit_cap
    tp[sl] = np.where(hit_cap, tc, np.take(tp, sl))


def _ellipsoid_pass(prep: Prepared, rot: np.ndarray, centre: np.ndarray, cam: Camera, pose: Pose):
    """Camera-frame constants of the yawed ellipsoids → (rect [M, 4], zmin [M], hits), as in :func:`_cone_pass`."""
    ecx, ecy, ecz, cs, sn, rx, ry, rz = prep.ell_par
    e_cam = rotate(rot.T, ecx - centre[0], ecy - centre[1], ecz - centre[2])
    rect, zmin = _project_visible(prep.ell_corners, e_cam, prep.ell_reach, cam, pose)
    zero, one = np.zeros_like(cs), np.ones_like(cs)
    yaw_t = np.stack([np.stack([cs, sn, zero], 1), np.stack([-sn, cs, zero], 1),
                      np.stack([zero, zero, one], 1)], 1)  # [M, 3, 3] world → local
    scale = np.stack([rx, ry, rz], 1)[:, :, None]
    M = (yaw_t[:, :, :, None] * rot[None, None]).sum(2) / scale  # [M, 3, 3] camera direction → scaled local
    lo = -(yaw_t * (np.stack([ecx, ecy, ecz], 1) - centre)[:, None, :]).sum(2) / scale[..., 0]
    par = np.concatenate([M.reshape(-1, 9), lo, (lo * lo).sum(1, keepdims=True) - 1], 1).T.astype(F32)

    def hits(batch, counts, pix, u, v):
        m00, m01, m02, m10, m11, m12, m20, m21, m22, lx, ly, lz, pc = np.repeat(par[:, batch], counts, axis=1)
        ex, ey, ez = u * m00 + v * m01 + m02, u * m10 + v * m11 + m12, u * m20 + v * m21 + m22
        A = ex * ex + ey * ey + ez * ez
        B = lx * ex + ly * ey + lz * ez
        disc = B * B - A * pc
        tp = (-B - np.sqrt(np.maximum(disc, 0))) / A
        return np.where((disc > 0) & (tp > NEAR), tp, np.inf).astype(F32), None

    return rect, zmin, hits
