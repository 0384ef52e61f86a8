"""Vectorised NumPy ray caster for the synthetic forest.

One frame:

1. The ground heightfield is intersected on a coarse grid of rays (every 4th pixel; plane start, then
   Newton steps on the height function) and everything smooth about the ground (inverse depth,
   shading, shadow, fog, mip level, sky colour) is bilinearly upsampled. Inverse depth of a plane is
   affine in pixel coordinates, so on the planar corridor the upsampled depth is exact.
2. Every primitive is projected to a pixel rectangle (its bounding box clipped at the near plane);
   the (pixel, primitive) pairs of all rectangles are intersected in one batch per primitive kind
   and a z-buffer (``np.minimum.at``) keeps the nearest hit.
3. Full-resolution work is only the leaf-litter lookup and the shading of primitive pixels. Sun
   shadows come from an orthographic shadow map cast with the same machinery from the sun;
   dappled canopy light, sky, haze, exposure and a filmic tone curve finish the picture.

Arrays are float32 and laid out component-first ([3, N]) so each arithmetic step is one contiguous pass.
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
MAT_LO_T, MAT_DELTA_T = np.ascontiguousarray(MAT_LO.T), np.ascontiguousarray((MAT_HI - MAT_LO).T)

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
    """[3, H*W] float32 camera-frame directions with z = 1, so a ray parameter is the z-depth."""
    u, v = np.meshgrid(np.arange(cam.width, dtype=F32), np.arange(cam.height, dtype=F32))
    return np.stack([(u.ravel() - cam.cx) / cam.fx, (v.ravel() - cam.cy) / cam.fy, np.ones(u.size, F32)])


@lru_cache(maxsize=4)
def _coarse_rays(cam: CameraModel) -> np.ndarray:
    """[3, h*w] rays of the coarse grid u = 4i - 2.5 (one cell beyond each border), see :func:`_upsample`."""
    gu = np.arange(cam.width // COARSE + 2, dtype=F32) * COARSE - (COARSE / 2 + 0.5)
    gv = np.arange(cam.height // COARSE + 2, dtype=F32) * COARSE - (COARSE / 2 + 0.5)
    u, v = np.meshgrid(gu, gv)
    return np.stack([(u.ravel() - cam.cx) / cam.fx, (v.ravel() - cam.cy) / cam.fy, np.ones(u.size, F32)])


def _upsample(coarse: np.ndarray, cam: CameraModel) -> np.ndarray:
    """Exact bilinear interpolation of a coarse-grid field [h*w] to every pixel → [H*W] contiguous."""
    h, w = cam.height // COARSE + 2, cam.width // COARSE + 2
    big = cv2.resize(coarse.reshape(h, w), (w * COARSE, h * COARSE), interpolation=cv2.INTER_LINEAR)
    return np.ascontiguousarray(big[COARSE:COARSE + cam.height, COARSE:COARSE + cam.width]).ravel()


@lru_cache(maxsize=4)
def _vignette(cam: CameraModel) -> np.ndarray:
    d = _camera_rays(cam)
    return (1.0 / (1.0 + 0.35 * (d[0] ** 2 + d[1] ** 2)) ** 2).astype(F32)  # cos^4-like falloff


@lru_cache(maxsize=1)
def _tone_lut() -> np.ndarray:
    """Linear exposure-scaled radiance (quantised to 1/1024) → 8-bit sRGB through a soft filmic shoulder."""
    x = np.arange(4096, dtype=np.float64) / 1024.0
    y = 1.0 - np.exp(-1.6 * x)
    y = np.where(y <= 0.0031308, 12.92 * y, 1.055 * np.power(y, 1 / 2.4) - 0.055)
    return np.clip(np.round(y * 255.0), 0, 255).astype(np.uint8)


@lru_cache(maxsize=1)
def _grain() -> np.ndarray:
    """Sensor grain table [1024, 1024] int16 in 1/1024 units; frames read random windows of it."""
    rng = np.random.default_rng(7)
    return np.round(rng.normal(0.0, 1.0, (1024, 1024)) * 3).astype(np.int16)


# ------------------------------------------------------------------------------------ scene preparation


@dataclass
class _Prepared:
    """Per-scene arrays the renderer derives once (SoA parameters, bounding boxes, texture frames)."""

    cone_par: tuple  # cx, cy, cz, wx, wy, wz, half, a, b: each [K]; radius r(s) = a + b·s
    cone_corners: np.ndarray  # [K, 8, 3]
    cone_frame: np.ndarray  # [6, K] two unit vectors across the axis (texture angle reference)
    cone_tint: np.ndarray  # [3, K]
    ell_tint: np.ndarray  # [3, M]
    cone_reach: np.ndarray  # [K] bounding radius around the centre
    ell_par: tuple  # cx, cy, cz, cos yaw, sin yaw, rx, ry, rz: each [M]
    ell_corners: np.ndarray  # [M, 8, 3]
    ell_reach: np.ndarray  # [M]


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
    cone_par = (*c.centre.T.astype(F32), *axis.T, c.half.astype(F32), a, b)
    cy, sy = np.cos(e.yaw).astype(F32), np.sin(e.yaw).astype(F32)
    rot = np.zeros((len(e), 3, 3), F32)
    rot[:, 0, 0], rot[:, 1, 0], rot[:, 0, 1], rot[:, 1, 1], rot[:, 2, 2] = cy, sy, -sy, cy, 1
    ell_axes = rot * e.radii[:, None, :]
    prepared = _Prepared(
        cone_par=tuple(np.ascontiguousarray(p) for p in cone_par),
        cone_corners=corners(c.centre.astype(F32), half_axes),
        cone_frame=np.ascontiguousarray(np.concatenate([e1, e2], 1).T),
        cone_tint=np.ascontiguousarray(c.tint.T.astype(F32)),
        ell_tint=np.ascontiguousarray(e.tint.T.astype(F32)),
        cone_reach=np.sqrt(c.half**2 + rmax**2),
        ell_par=(*e.centre.T.astype(F32), cy, sy, *e.radii.T.astype(F32)),
        ell_corners=corners(e.centre.astype(F32), ell_axes),
        ell_reach=e.radii.max(1) if len(e) else np.zeros(0, F32),
    )
    object.__setattr__(scene, "_prepared", prepared)
    return prepared


def corners(centre: np.ndarray, half_axes: np.ndarray) -> np.ndarray:
    """Box corners [K, 8, 3] from centres [K, 3] and half-axis columns [K, 3, 3]."""
    return centre[:, None, :] + np.einsum("cj,kij->kci", _SIGNS, half_axes)


def scene_boxes(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """World bounding-box corners of the scene's cones [K, 8, 3] and ellipsoids [M, 8, 3]."""
    p = _prepare(scene)
    return p.cone_corners, p.ell_corners


# --------------------------------------------------------------------------------------------- culling


def project_boxes(box_corners: np.ndarray, cam: CameraModel, pose: Pose, with_depth: bool = False):
    """Pixel rectangles [K, 4] (x0, y0, x1, y1 inclusive) of boxes clipped at the near plane; -1 if unseen.

    ``with_depth`` also returns each box's smallest camera z [K] (a lower bound of its hits' depth).
    """
    pc = (box_corners - pose.centre[None, None, :].astype(F32)) @ pose.rot.astype(F32)  # [K, 8, 3] camera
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


def _pairs(rect: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """All (pixel, primitive) pairs of the rectangles [K, 4] → (pix, prim, x, y) each [P], area [K].

    Pairs are ordered by primitive, so per-primitive constants expand with ``np.repeat(c, area)``.
    """
    w = np.where(rect[:, 0] >= 0, rect[:, 2] - rect[:, 0] + 1, 0)
    h = np.where(rect[:, 0] >= 0, rect[:, 3] - rect[:, 1] + 1, 0)
    area = w * h
    prim = np.repeat(np.arange(len(rect), dtype=np.int32), area)
    local = np.arange(int(area.sum()), dtype=np.int32) - np.repeat((np.cumsum(area) - area).astype(np.int32), area)
    wk = np.repeat(np.maximum(w, 1).astype(np.int32), area)
    row = local // wk
    xs = np.repeat(rect[:, 0].astype(np.int32), area) + (local - row * wk)
    ys = np.repeat(rect[:, 1].astype(np.int32), area) + row
    return ys * width + xs, prim, xs, ys, area


# ------------------------------------------------------------------------------------------ intersection


def _cone_hit(o, d, par):
    """Nearest t of rays o + t·d with capped cones; o, d: 3-tuples of [P] arrays or scalars. inf = miss.

    ``par``: gathered cone parameters (cx, cy, cz, wx, wy, wz, half, a, b), radius r(s) = a + b·s.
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
    """Nearest t of rays with yawed ellipsoids; ``par`` = (cx, cy, cz, cos, sin, rx, ry, rz) gathered."""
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

    The ground lies between the planes ±(Σ amplitudes) around the mean plane: march from the entry of
    the upper plane to the exit of the lower one, take the first sign change of the height above the
    ground, then refine it by regula falsi (exact in one step where the ground is planar).
    """
    ox, oy, oz = (F32(v) for v in origin)
    dx, dy, dz = D
    denom = dz - F32(ground.gx) * dx - F32(ground.gy) * dy
    down = denom < -1e-5
    safe = np.where(down, denom, F32(-1))
    top = F32(np.abs(ground.amp).sum() + 1e-3)
    base = F32(ground.gx) * ox + F32(ground.gy) * oy - oz
    t_in = np.clip((base + top) / safe, NEAR, FAR)
    t_out = np.clip((base - top) / safe, NEAR, FAR)

    def above(t):
        return oz + t * dz - ground.height(ox + t * dx, oy + t * dy)[0]

    steps = np.linspace(0, 1, samples, dtype=F32)[:, None]
    ts = t_in + steps * (t_out - t_in)  # [S, n]
    f = above(ts)
    below = f <= 0
    first = np.argmax(below, 0)
    found = down & below.any(0) & (first > 0)
    cols = np.arange(ts.shape[1])
    k = np.maximum(first, 1)
    a, b = ts[k - 1, cols], ts[k, cols]
    fa, fb = f[k - 1, cols], f[k, cols]
    for _ in range(refine):
        t_new = np.where(fa - fb > 1e-9, a + fa * (b - a) / np.maximum(fa - fb, 1e-9), 0.5 * (a + b))
        fn = above(t_new)
        hit = fn <= 0
        b, fb = np.where(hit, t_new, b), np.where(hit, fn, fb)
        a, fa = np.where(hit, a, t_new), np.where(hit, fa, fn)
    t = np.where(np.abs(fa) < np.abs(fb), a, b)  # the bracket end nearer the surface
    return np.where(found & (t < FAR), t, np.inf).astype(F32)


def _cast(scene: Scene, O, D, t0: np.ndarray, cone_rect, ell_rect, width: int) -> tuple[np.ndarray, dict]:
    """Z-buffer the primitives over base hits ``t0`` [N].

    ``O``/``D``: ray origins and directions, each either a [3, N] array or a 3-tuple of scalars.
    Returns (t [N], winners {kind: (pix, prim, cap)}) with kind 1 = cone, 2 = ellipsoid.
    """
    prep = _prepare(scene)
    t = t0.copy()
    found = {}
    for kind, rect, par, hit_fn in ((1, cone_rect, prep.cone_par, _cone_hit), (2, ell_rect, prep.ell_par,
                                                                                 _ellipsoid_hit)):
        if rect is None or not len(rect):
            continue
        pix, prim, _, _, _ = _pairs(rect, width)
        if not len(pix):
            continue
        o = tuple(O[i, pix] for i in range(3)) if isinstance(O, np.ndarray) else O
        d = tuple(D[i, pix] for i in range(3)) if isinstance(D, np.ndarray) else D
        res = hit_fn(o, d, tuple(p[prim] for p in par))
        tp, cap = res if kind == 1 else (res, None)
        hit = tp < t[pix]
        pix, prim, tp = pix[hit], prim[hit], tp[hit]
        np.minimum.at(t, pix, tp)
        found[kind] = (pix, prim, tp, cap[hit] if cap is not None else None)
    winners = {}
    for kind, (pix, prim, tp, cap) in found.items():
        win = tp == t[pix]
        winners[kind] = (pix[win], prim[win], cap[win] if cap is not None else None)
    return t, winners


def _batches(rect: np.ndarray, zmin: np.ndarray, n_batches: int = 3) -> list[np.ndarray]:
    """Visible primitives sorted near to far, cut into batches of about equal pixel area."""
    vis = np.flatnonzero(rect[:, 0] >= 0)
    vis = vis[np.argsort(zmin[vis], kind="stable")]
    area = (rect[vis, 2] - rect[vis, 0] + 1) * (rect[vis, 3] - rect[vis, 1] + 1)
    edges = np.searchsorted(np.cumsum(area), np.linspace(0, area.sum(), n_batches + 1)[1:-1])
    return [b for b in np.split(vis, edges) if len(b)]


def _survivors(t: np.ndarray, rect: np.ndarray, zmin: np.ndarray, width: int):
    """Pairs of the rectangles whose pixel is not already covered by something nearer than the primitive."""
    pix, prim, xs, ys, _ = _pairs(rect, width)
    keep = t[pix] > zmin[prim]
    return pix[keep], prim[keep], xs[keep], ys[keep]


def _cast_camera(scene: Scene, cam: CameraModel, pose: Pose, t0: np.ndarray) -> tuple[np.ndarray, dict]:
    """Z-buffer the primitives over the ground depth ``t0`` [N] for the pinhole camera.

    Works in camera coordinates, where every ray starts at 0 with direction (u', v', 1): all terms that
    depend only on the primitive are folded into per-primitive constants, and a pair costs a few dozen
    flops on its pixel coordinates. Primitives go near to far in batches; a pair whose pixel already
    holds a hit nearer than the primitive's box is dropped before any intersection maths (occlusion
    culling by the z-buffer). Returns (t [N], winners {kind: (pix, prim, cap)}).
    """
    prep = _prepare(scene)
    rot, centre = pose.rot.astype(F32), pose.centre.astype(F32)
    ifx, ify = F32(1 / cam.fx), F32(1 / cam.fy)
    ox, oy = F32(-cam.cx / cam.fx), F32(-cam.cy / cam.fy)
    t = t0.copy()
    found = {1: [], 2: []}
    cones, ell = scene.cones, scene.ellipsoids
    if len(cones):
        rect, zmin = project_boxes(prep.cone_corners, cam, pose, with_depth=True)
        rect[np.linalg.norm(cones.centre - centre, axis=1) - prep.cone_reach > RANGE] = -1
        cx, cy, cz, wx, wy, wz, half, a, b = prep.cone_par
        c = (np.stack([cx, cy, cz], 1) - centre) @ rot  # [K, 3] camera frame
        w = np.stack([wx, wy, wz], 1) @ rot
        qw = -(c * w).sum(1)  # the camera's coordinate along each axis
        qq = (c * c).sum(1)
        rs = a + b * qw
        # Caps can be entered first only by a camera outside the cone's slab; trunks never need them.
        needs_cap = np.abs(qw) > half
        par = np.stack([w[:, 0], w[:, 1], w[:, 2], c[:, 0], c[:, 1], c[:, 2], qw, qq, qw + b * rs,
                        qq - qw * qw - rs * rs, half, 1 + b * b, a, b, needs_cap]).astype(F32)  # [15, K]
        for batch in _batches(rect, zmin):
            pix, prim, xs, ys = _survivors(t, rect[batch], zmin[batch], cam.width)
            if not len(pix):
                continue
            pwx, pwy, pwz, pcx, pcy, pcz, pqw, pqq, kappa, pc, phalf, onepb2, pa, pb, pcap = par[:, batch[prim]]
            u = xs * ifx + ox
            v = ys * ify + oy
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
            sl = np.flatnonzero(pcap > 0)
            if len(sl):
                dws = dw[sl]
                sc = -phalf[sl] * np.sign(dws)
                tc = (sc - pqw[sl]) / np.where(dws == 0, 1e-9, dws)
                rc = pa[sl] + pb[sl] * sc
                perp2 = pqq[sl] - 2 * tc * qdn[sl] + tc * tc * dd[sl] - sc * sc
                hit_cap = (tc > NEAR) & (perp2 <= rc * rc) & (tc < tp[sl])
                cap[sl] = hit_cap
                tp[sl] = np.where(hit_cap, tc, tp[sl])
            hit = tp < t[pix]
            np.minimum.at(t, pix[hit], tp[hit])
            found[1].append((pix[hit], batch[prim[hit]], tp[hit], cap[hit]))
    if len(ell):
        rect, zmin = project_boxes(prep.ell_corners, cam, pose, with_depth=True)
        rect[np.linalg.norm(ell.centre - centre, axis=1) - prep.ell_reach > RANGE] = -1
        ecx, ecy, ecz, cs, sn, rx, ry, rz = prep.ell_par
        zero, one = np.zeros_like(cs), np.ones_like(cs)
        yaw_t = np.stack([np.stack([cs, sn, zero], 1), np.stack([-sn, cs, zero], 1),
                          np.stack([zero, zero, one], 1)], 1)  # [M, 3, 3] world → local
        scale = np.stack([rx, ry, rz], 1)[:, :, None]
        M = yaw_t @ rot / scale  # [M, 3, 3] camera direction → scaled local direction
        lo = -np.einsum("mij,mj->mi", yaw_t, np.stack([ecx, ecy, ecz], 1) - centre) / scale[..., 0]
        par = np.concatenate([M.reshape(-1, 9), lo, (lo * lo).sum(1, keepdims=True) - 1], 1).T.astype(F32)
        for batch in _batches(rect, zmin, 2):
            pix, prim, xs, ys = _survivors(t, rect[batch], zmin[batch], cam.width)
            if not len(pix):
                continue
            m00, m01, m02, m10, m11, m12, m20, m21, m22, lx, ly, lz, pc = par[:, batch[prim]]
            u = xs * ifx + ox
            v = ys * ify + oy
            ex, ey, ez = u * m00 + v * m01 + m02, u * m10 + v * m11 + m12, u * m20 + v * m21 + m22
            A = ex * ex + ey * ey + ez * ez
            B = lx * ex + ly * ey + lz * ez
            disc = B * B - A * pc
            tp = (-B - np.sqrt(np.maximum(disc, 0))) / A
            tp = np.where((disc > 0) & (tp > NEAR), tp, np.inf).astype(F32)
            hit = tp < t[pix]
            np.minimum.at(t, pix[hit], tp[hit])
            found[2].append((pix[hit], batch[prim[hit]], tp[hit], None))
    winners = {}
    for kind, parts in found.items():
        if not parts:
            continue
        pix = np.concatenate([p[0] for p in parts])
        prim = np.concatenate([p[1] for p in parts])
        tp = np.concatenate([p[2] for p in parts])
        win = tp == t[pix]
        cap = np.concatenate([p[3] for p in parts])[win] if kind == 1 else None
        winners[kind] = (pix[win], prim[win], cap)
    return t, winners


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
    grid = (np.arange(res, dtype=F32) - (res - 1) / 2) * texel
    ga, gb = (g.ravel() for g in np.meshgrid(grid, grid))
    O = (centre + lift * L)[:, None] + e1[:, None] * ga + e2[:, None] * gb  # [3, res²]

    def rects(box_corners):
        if not len(box_corners):
            return None
        rel = box_corners - centre
        ua = (rel @ e1) / texel + (res - 1) / 2
        vb = (rel @ e2) / texel + (res - 1) / 2
        rect = np.stack([np.floor(ua.min(1)), np.floor(vb.min(1)), np.ceil(ua.max(1)), np.ceil(vb.max(1))], 1)
        seen = (rect[:, 2] >= 0) & (rect[:, 0] <= res - 1) & (rect[:, 3] >= 0) & (rect[:, 1] <= res - 1)
        rect = np.clip(rect, 0, res - 1).astype(np.int64)
        rect[~seen] = -1
        return rect

    base = np.full(res * res, np.inf, F32)
    t, _ = _cast(scene, O.astype(F32), tuple(-L), base, rects(prep.cone_corners), rects(prep.ell_corners), res)
    return _ShadowMap(t.reshape(res, res), centre, e1, e2, L, texel, lift)


def _sunlit(smap: _ShadowMap | None, P: np.ndarray) -> np.ndarray:
    """Fraction of sun reaching world points P [3, n]: 4-tap percentage-closer filter of the map."""
    if smap is None:
        return np.ones(P.shape[1], F32)
    res = smap.depth.shape[0]
    rel = P - smap.centre[:, None]
    ua = (smap.e1 @ rel) / F32(smap.texel) + F32((res - 1) / 2)
    vb = (smap.e2 @ rel) / F32(smap.texel) + F32((res - 1) / 2)
    depth = F32(smap.lift) - smap.L @ rel - F32(0.06)  # bias against self-shadowing
    i0, j0 = np.floor(ua).astype(np.int64), np.floor(vb).astype(np.int64)
    fu, fv = ua - i0, vb - j0
    inside = (i0 >= 0) & (j0 >= 0) & (i0 < res - 1) & (j0 < res - 1)
    flat = smap.depth.ravel()
    base = np.clip(j0, 0, res - 2) * res + np.clip(i0, 0, res - 2)
    lit = ((flat[base] >= depth) * (1 - fu) + (flat[base + 1] >= depth) * fu) * (1 - fv)
    lit += ((flat[base + res] >= depth) * (1 - fu) + (flat[base + res + 1] >= depth) * fu) * fv
    return np.where(inside, lit, 1.0).astype(F32)


def _dapple(scene: Scene, P: np.ndarray) -> np.ndarray:
    """Sunlight let through by canopy gaps, projected along the sun onto points P [3, n]."""
    ses, tex = scene.session, textures()
    L = ses.sun_dir
    lz = max(float(L[2]), 0.2)
    gap = tex.patches.sample((P[0] - P[2] * F32(L[0] / lz)) * F32(0.45) + F32(50.0),
                             (P[1] - P[2] * F32(L[1] / lz)) * F32(0.45) + F32(20.0))
    return np.clip((gap - F32(1.0 - ses.canopy)) / F32(0.08) + F32(0.5), 0, 1)


# ------------------------------------------------------------------------------------------- rendering


def render(scene: Scene, cam: CameraModel, pose: Pose, rng: np.random.Generator,
           shadows: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render one frame → (rgb uint8 [H, W, 3] in RGB order, z-depth float32 [H, W] (inf = sky), kind).

    ``kind`` int8 [H, W]: 0 ground or sky, 1 cone primitive, 2 ellipsoid primitive.
    """
    tex, ses = textures(), scene.session
    prep = _prepare(scene)
    H, W, N = cam.height, cam.width, cam.height * cam.width
    rot = pose.rot.astype(F32)
    origin = pose.centre.astype(F32)
    rays = _camera_rays(cam)
    # World directions, rows x and y only (z is needed on primitive pixels alone).
    Dx = rot[0, 0] * rays[0] + rot[0, 1] * rays[1] + rot[0, 2]
    Dy = rot[1, 0] * rays[0] + rot[1, 1] * rays[1] + rot[1, 2]
    smap = None
    if shadows and (len(scene.cones) or len(scene.ellipsoids)):
        smap = getattr(scene, "_shadows", None)
        if smap is None:  # no map for the sequence: cast one over the 16 m square ahead of the camera
            fwd = pose.rot[:, 2].astype(F32).copy()
            fwd[2] = 0
            fwd /= max(float(np.linalg.norm(fwd)), 1e-6)
            smap = _shadow_map(scene, pose.centre + fwd * 7.0, 8.0, 256)
    haze = ses.haze_rgb.astype(F32)

    # Ground and sky on the coarse grid.
    Dc = rot @ _coarse_rays(cam)
    tc = _ground_hit(scene.ground, origin, Dc)
    hit = np.isfinite(tc)
    ttc = np.where(hit, tc, FAR)
    Pc = origin[:, None] + ttc * Dc
    _, hx, hy = scene.ground.height(Pc[0], Pc[1])
    inv = 1 / np.sqrt(hx * hx + hy * hy + 1)
    nc = np.stack([-hx * inv, -hy * inv, inv])  # [3, n] ground normal
    dnorm = np.sqrt((Dc * Dc).sum(0))
    slant = np.maximum(np.abs((nc * Dc).sum(0)) / dnorm, 0.15)
    level = np.log2(np.maximum(ttc / (F32(cam.fx) * slant * F32(tex.litter.texel)), 1.0))
    sun_c = np.maximum(ses.sun_dir.astype(F32) @ nc, 0) * _sunlit(smap, Pc) * _dapple(scene, Pc)
    fog_c = 1 - np.exp(-ttc * dnorm / F32(ses.haze_dist))
    patch = tex.patches.sample(Pc[0] * F32(0.7) + F32(13.0), Pc[1] * F32(0.7))
    moss_c = np.clip((patch - 0.62) * 5, 0, 1) * F32(0.8)
    trail_c = np.clip(1.0 - np.abs(Pc[1]) / 0.5, 0, 1) * np.clip(patch * 1.6 - 0.2, 0, 1) * F32(0.55)
    elev = np.clip(Dc[2] / dnorm, -0.2, 1.0)
    leaves = tex.patches.sample(Dc[0] / dnorm / (elev + 0.35) * 14.0, Dc[1] / dnorm / (elev + 0.35) * 14.0)
    opening = np.clip((leaves - (1.0 - ses.canopy * 0.9)) / 0.15, 0, 1)
    low = np.clip(1 - elev * 4, 0, 1)  # near the horizon the forest fades into haze
    sky_c = [(CANOPY[i] * (0.6 + leaves) * (1 - opening) + F32(ses.sky_rgb[i]) * opening) * (1 - low) + haze[i] * low
             for i in range(3)]
    inv_t = np.where(hit, 1 / ttc, 0).astype(F32)
    up = {name: _upsample(field.astype(F32), cam) for name, field in (
        ("w", inv_t), ("sun", sun_c), ("amb", 0.55 + 0.45 * nc[2]), ("fog", fog_c), ("moss", moss_c),
        ("trail", trail_c), ("level", level), ("r", sky_c[0]), ("g", sky_c[1]), ("b", sky_c[2]))}

    # Full-resolution ground depth, then the primitives on top of it.
    ground = up["w"] > F32(1 / FAR)
    t_ground = np.where(ground, 1 / np.maximum(up["w"], F32(1 / FAR)), np.inf).astype(F32)
    t, winners = _cast_camera(scene, cam, pose, t_ground)

    # Ground colour everywhere (cheaper than gathering the ground pixels): litter, moss, trail, light, fog.
    tg = np.where(ground, t_ground, FAR)
    litter = tex.litter.sample(origin[0] + tg * Dx, origin[1] + tg * Dy, level=up["level"])  # [3, N]
    image = np.empty((3, N), F32)
    moss, trail, fog = up["moss"], up["trail"], up["fog"]
    mix_green = litter[1] * F32(2.5)
    mix_trail = F32(0.7) + litter[0] * F32(2.4)
    sun_rgb, amb_rgb = ses.sun_rgb.astype(F32), ses.ambient_rgb.astype(F32)
    for i in range(3):
        col = litter[i] + moss * (MOSS_LO[i] + (MOSS_HI[i] - MOSS_LO[i]) * mix_green - litter[i])
        col += trail * (TRAIL[i] * mix_trail - col)
        light = sun_rgb[i] * up["sun"] + amb_rgb[i] * up["amb"]
        image[i] = np.where(ground, col * light * (1 - fog) + haze[i] * fog, up["rgb"[i]])

    kind = np.zeros(N, np.int8)
    for k, (pix, prim, cap) in winners.items():
        kind[pix] = k
        Dp = rot @ rays[:, pix]  # [3, n]
        P = origin[:, None] + t[pix] * Dp
        footprint = t[pix] / F32(cam.fx)
        albedo, normal = (_shade_cones(scene, prep, prim, cap, P, footprint) if k == 1
                          else _shade_ellipsoids(scene, prim, P, footprint))
        ndl = np.maximum(ses.sun_dir.astype(F32) @ normal, 0)
        sun = ndl * _sunlit(smap, P) * _dapple(scene, P)
        amb = 0.55 + 0.45 * normal[2]
        fogp = 1 - np.exp(-t[pix] * np.sqrt((Dp * Dp).sum(0)) / F32(ses.haze_dist))
        for i in range(3):
            image[i, pix] = albedo[i] * (sun_rgb[i] * sun + amb_rgb[i] * amb) * (1 - fogp) + haze[i] * fogp

    gain = F32(ses.exposure * 1024) * _vignette(cam)
    q = np.empty((H, W, 3), np.int32)
    gy, gx = (int(v) for v in rng.integers(0, 1024 - max(H, W) // 2, 2))
    grain = _grain()[gy:gy + (H + 1) // 2, gx:gx + (W + 1) // 2].repeat(2, 0).repeat(2, 1)[:H, :W]
    for i in range(3):
        q[..., i] = (image[i] * (gain * F32(ses.tint[i]))).reshape(H, W) + grain
    rgb = _tone_lut()[np.clip(q, 0, 4095)]
    return rgb, t.reshape(H, W), kind.reshape(H, W)


def _shade_cones(scene: Scene, prep: _Prepared, k: np.ndarray, cap: np.ndarray, P: np.ndarray,
                 footprint: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Albedo and normal [3, n] of cone hits: bark fibres along the axis, moss, light cut faces."""
    tex, cones = textures(), scene.cones
    cx, cy, cz, wx, wy, wz, half, a, b = (p[k] for p in prep.cone_par)
    q = P - np.stack([cx, cy, cz])
    w = np.stack([wx, wy, wz])
    s = (q * w).sum(0)
    perp = q - s * w
    r = a + b * s
    n = np.where(cap, np.sign(s) * w, perp - (r * b) * w)
    n /= np.maximum(np.sqrt((n * n).sum(0)), 1e-9)
    e = prep.cone_frame[:, k]  # [6, n]
    pu = perp[0] * e[0] + perp[1] * e[1] + perp[2] * e[2]
    pv = perp[0] * e[3] + perp[1] * e[4] + perp[2] * e[5]
    arc = pu + pv  # a coordinate around the axis; its foreshortening at the silhouette looks like bark
    kf = k.astype(F32)  # per-primitive texture offsets, so neighbours do not share a pattern
    mat = cones.material[k]
    val = tex.bark.sample(arc + kf * F32(0.37), s + kf * F32(1.7), footprint)
    fine = tex.fine.sample(arc * 2.0, s * 2.0 + kf * F32(0.11), footprint)
    val = np.where(IS_BARK[mat], val, fine)
    lo, delta = MAT_LO_T[:, mat], MAT_DELTA_T[:, mat]
    cut = cap & IS_CUT[mat]
    if cut.any():
        ring = 0.5 + 0.5 * np.sin(np.sqrt(pu * pu + pv * pv) * 180.0)
        val = np.where(cut, 0.6 * fine + 0.4 * ring, val)
        lo = np.where(cut, CUT_LO[:, None], lo)
        delta = np.where(cut, (CUT_HI - CUT_LO)[:, None], delta)
    col = (lo + delta * val) * prep.cone_tint[:, k]
    # Moss grows at the foot of trunks and on the upper side of logs.
    vertical = np.abs(wz) > 0.8
    where = np.where(vertical, np.clip(1.0 - (s + half) / 0.9, 0, 1), np.clip(n[2] * 1.4, 0, 1))
    mp = tex.patches.sample(P[0] + P[2], P[1] - P[2], footprint)
    m = np.clip((mp - 1.0 + cones.moss[k]) * 4, 0, 1) * where * (~cut)
    col += m * (MOSS_LO[:, None] + (MOSS_HI - MOSS_LO)[:, None] * fine - col)
    return col.astype(F32), n.astype(F32)


def _shade_ellipsoids(scene: Scene, k: np.ndarray, P: np.ndarray, footprint: np.ndarray):
    """Albedo and normal [3, n] of ellipsoid hits: lichen-spotted rocks, clumpy foliage."""
    tex, ell = textures(), scene.ellipsoids
    cs, sn = np.cos(ell.yaw[k]), np.sin(ell.yaw[k])
    rx, ry, rz = ell.radii[k].T
    q = P - ell.centre[k].T
    lx, ly, lz = (cs * q[0] + sn * q[1]) / rx, (cs * q[1] - sn * q[0]) / ry, q[2] / rz
    gx, gy = lx / rx, ly / ry  # gradient in the local frame, then back to the world
    n = np.stack([cs * gx - sn * gy, sn * gx + cs * gy, lz / rz])
    mat = ell.material[k]
    leaf = mat == LEAF
    scale = np.where(leaf, 2.2, 1.0).astype(F32)
    val = tex.fine.sample((P[0] + P[2] * 0.6) * scale, (P[1] - P[2] * 0.8) * scale, footprint)
    # Foliage: broken, clumpy normals read as leaves rather than a smooth ball.
    n /= np.maximum(np.sqrt((n * n).sum(0)), 1e-9)
    jitter = (val - 0.5) * np.where(leaf, 1.6, 0.5)
    n = n + jitter * np.stack([np.sin(val * 40), np.cos(val * 31), np.sin(val * 23)])
    n /= np.maximum(np.sqrt((n * n).sum(0)), 1e-9)
    v2 = np.where(leaf, np.clip((val - 0.25) * 1.6, 0, 1) ** 1.5, val)
    col = (MAT_LO_T[:, mat] + MAT_DELTA_T[:, mat] * v2) * ell.tint[k].T
    lichen = np.clip((val - 0.7) * 4, 0, 1) * (mat == ROCK) * ell.moss[k]
    col += lichen * (MOSS_HI[:, None] - col)
    return col.astype(F32), n.astype(F32)
