"""Ground-plane RANSAC over the bottom rows of a depth map (docs/method.md §4, steps 2, 3 and 5).

All hypotheses are drawn and scored at once: three seed points each ([3, K] indices), normals by
one batched cross product, residuals of a scoring subset of seed points (``score_points``) against
every hypothesis by one matrix product ([K, 4] @ [4, M]). Hypotheses that cannot be the ground
under the camera (through the camera centre, or tilted past ``max_tilt_deg``) are not candidates.
The best candidate is refitted by least squares (SVD of the inliers' 3x3 scatter matrix) on its
inliers among *all* seed points.

Why the seed region only: RANSAC models the ground under the robot, and docs/method.md §4 draws the
hypotheses from the lowest rows. The inlier fraction is measured on the same points, so obstacles
higher in the image (which are what the prior is about) never make a good ground fit fail, while a
bottom region with no dominant plane (a bush, a wall filling the view) does.

Determinism: the generator is seeded with (seed, crc32(frame id)), stable across processes and
Python versions (Python's ``hash`` of a string is salted per process).
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from gaft.camera import Camera
from gaft.priors.geometry import Plane, oriented_plane

# Failure reasons (counted by ``gaft prior``; W_valid ≡ 0 for such frames).
NO_VALID_DEPTH = "no_valid_depth"
TOO_FEW_SEED_POINTS = "too_few_seed_points"
LOW_INLIER_FRACTION = "low_inlier_fraction"
DEGENERATE_SEED_POINTS = "degenerate_seed_points"
IMPLAUSIBLE_PLANE = "implausible_plane"


@dataclass(frozen=True)
class RansacConfig:
    """RANSAC settings; every value is a prior parameter (see :class:`gaft.priors.variants.Proximity`)."""

    seed_rows_frac: float = 0.15
    iterations: int = 256
    inlier_threshold: float = 0.02  # metres
    min_seed_points: int = 50
    min_inlier_frac: float = 0.3
    score_points: int = 512  # seed points used to score hypotheses (all of them when fewer)
    max_tilt_deg: float | None = 80.0  # reject planes this far from the camera's up axis (walls); None: off
    min_camera_height: float = 0.15  # metres; planes nearer the camera centre are not ground (see below)

    def validate(self) -> None:
        checks = [
            ("seed_rows_frac", 0 < self.seed_rows_frac <= 1, "0 < seed_rows_frac <= 1"),
            ("iterations", _is_int(self.iterations) and self.iterations >= 1, "an integer >= 1"),
            ("inlier_threshold", self.inlier_threshold > 0, "> 0 (metres)"),
            ("min_seed_points", _is_int(self.min_seed_points) and self.min_seed_points >= 3, "an integer >= 3"),
            ("min_inlier_frac", 0 <= self.min_inlier_frac <= 1, "0 <= min_inlier_frac <= 1"),
            ("score_points", _is_int(self.score_points) and self.score_points >= 3, "an integer >= 3"),
            ("max_tilt_deg", self.max_tilt_deg is None or 0 < self.max_tilt_deg <= 180, "null or in (0, 180]"),
            ("min_camera_height", self.min_camera_height >= 0, ">= 0 (metres)"),
        ]
        for key, ok, expected in checks:
            if not ok:
                raise ValueError(f"prior parameter {key!r} must be {expected}, got {getattr(self, key)!r}")


def _is_int(value) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


@dataclass(frozen=True)
class PlaneFit:
    plane: Plane | None
    failure: str | None  # one of the reasons above, None when the fit is usable
    seed_points: int  # valid pixels in the seed rows
    inliers: int  # of the refitted plane among the seed points
    detail: str = ""

    @property
    def ok(self) -> bool:
        return self.failure is None

    @property
    def inlier_fraction(self) -> float:
        return self.inliers / self.seed_points if self.seed_points else 0.0


def frame_rng(seed: int, frame_id: str) -> np.random.Generator:
    """Generator seeded from (prior seed, frame id), identical in every process."""
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, zlib.crc32(frame_id.encode("utf-8"))])


def seed_rows(height: int, seed_rows_frac: float) -> int:
    """Rows of the seed region: the lowest ``ceil(seed_rows_frac · height)``, at least one."""
    return min(height, max(1, math.ceil(seed_rows_frac * height - 1e-9)))


@lru_cache(maxsize=64)
def _band_rays(camera: Camera, rows: int) -> tuple[np.ndarray, np.ndarray]:
    rx, ry = camera.rays()
    return np.tile(rx, rows), np.repeat(ry[camera.height - rows:], camera.width)  # [rows · W] each, row-major


def seed_points(depth: np.ndarray, camera: Camera, seed_rows_frac: float) -> np.ndarray:
    """Valid points of the seed rows, homogeneous [4, N] float32 (x, y, z, 1)."""
    camera.check(depth.shape, "depth map")
    h, w = depth.shape
    rows = seed_rows(h, seed_rows_frac)
    rx, ry = _band_rays(camera, rows)
    band = depth[h - rows:].reshape(-1)  # [rows · W]
    idx = np.flatnonzero(band > 0)
    d = band[idx]
    points = np.empty((4, len(idx)), dtype=np.float32)
    np.multiply(d, rx[idx], out=points[0])
    np.multiply(d, ry[idx], out=points[1])
    points[2] = d
    points[3] = 1.0
    return points


def _count_rows(mask: np.ndarray) -> np.ndarray:
    """True entries per row of a [K, M] bool mask, M a multiple of 8 and at most 2040.

    Summing the rows as uint64 words adds eight byte lanes at once; no lane can overflow while each
    holds at most M / 8 ≤ 255 ones. About twice as fast as ``count_nonzero(axis=1)``.
    """
    lanes = mask.view(np.uint64).sum(axis=1, dtype=np.uint64)  # [K]
    return lanes.view(np.uint8).reshape(-1, 8).sum(axis=1, dtype=np.int64)


def hypotheses(points: np.ndarray, k: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """K planes through random triples of ``points`` [4, N]: (n, δ) rows [K, 4] float32 and usable [K] bool."""
    a, b, c = points[:3, rng.integers(0, points.shape[1], size=3 * k)].reshape(3, 3, k).transpose(1, 0, 2)
    u, v = b - a, c - a  # [3, K]
    hyp = np.empty((4, k), dtype=np.float32)
    hyp[0] = u[1] * v[2] - u[2] * v[1]
    hyp[1] = u[2] * v[0] - u[0] * v[2]
    hyp[2] = u[0] * v[1] - u[1] * v[0]
    norms = np.sqrt((hyp[:3] * hyp[:3]).sum(axis=0))  # [K]
    usable = norms > 1e-9  # repeated or collinear triples give no plane
    hyp[:3] /= np.where(usable, norms, 1.0)
    hyp[3] = -(hyp[:3] * a).sum(axis=0)
    return hyp.T, usable


def _plausible(hyp: np.ndarray, config: RansacConfig) -> np.ndarray:
    """Hypotheses [K, 4] that could be the ground under the camera, [K] bool.

    A plane through the camera centre and an image row holds every point of that row whatever its
    depth, so scattered depth (foliage) supports it well; but the camera is never on the ground
    (``min_camera_height``), and the ground's normal is near the camera's up axis (``max_tilt_deg``).
    """
    ok = np.abs(hyp[:, 3]) >= config.min_camera_height
    if config.max_tilt_deg is not None:
        up = -hyp[:, 1] * np.sign(hyp[:, 3])  # cosine of the tilt once oriented with δ > 0
        ok &= up >= math.cos(math.radians(config.max_tilt_deg))
    return ok


def fit_ground_plane(depth: np.ndarray, camera: Camera, config: RansacConfig, seed: int,
                     frame_id: str) -> PlaneFit:
    """RANSAC ground plane of a depth map [H, W] float32 metres (0 invalid); never raises on bad data."""
    points = seed_points(depth, camera, config.seed_rows_frac)  # [4, N]
    n = points.shape[1]
    if n < config.min_seed_points:
        reason = NO_VALID_DEPTH if n == 0 and not (depth > 0).any() else TOO_FEW_SEED_POINTS
        return PlaneFit(None, reason, n, 0, f"{n} valid seed points, need {config.min_seed_points}")
    rng = frame_rng(seed, frame_id)
    hyp, usable = hypotheses(points, config.iterations, rng)  # [K, 4], [K]
    if not usable.any():
        return PlaneFit(None, DEGENERATE_SEED_POINTS, n, 0, "every sampled triple is collinear")
    m = min(n, config.score_points)
    width = -(-m // 8) * 8
    scorers = np.empty((4, width), dtype=np.float32)  # [4, M8]
    scorers[:, :m] = points if m == n else points[:, rng.integers(0, n, size=m)]
    scorers[:, m:] = np.inf  # padding columns never score
    residual = hyp @ scorers  # [K, M8]
    np.abs(residual, out=residual)
    inside = residual < config.inlier_threshold
    counts = _count_rows(inside) if width <= 2040 else np.count_nonzero(inside, axis=1)  # [K]
    candidates = usable & _plausible(hyp, config)
    if not candidates.any():
        return PlaneFit(None, IMPLAUSIBLE_PLANE, n, 0, "no sampled plane could be the ground (all pass within "
                        "min_camera_height of the camera or tilt more than max_tilt_deg)")
    counts[~candidates] = -1
    best = hyp[int(np.argmax(counts))]  # [4]
    inliers = np.abs(best @ points) < config.inlier_threshold  # [N]
    plane = _refit(points, inliers, scorers[:3, :m].mean(axis=1))
    if plane is None:
        return PlaneFit(None, DEGENERATE_SEED_POINTS, n, int(inliers.sum()), "inliers do not span a plane")
    # Inliers are counted again against the refitted plane, which is the one the prior uses.
    refit = np.array([*plane.normal, plane.offset], dtype=np.float32)
    count = int(np.count_nonzero(np.abs(refit @ points) < config.inlier_threshold))
    if count < config.min_inlier_frac * n:
        return PlaneFit(None, LOW_INLIER_FRACTION, n, count,
                        f"inlier fraction {count / n:.3f} < min_inlier_frac {config.min_inlier_frac}")
    if plane.offset < config.min_camera_height:
        return PlaneFit(None, IMPLAUSIBLE_PLANE, n, count, f"plane passes {plane.offset:.3f} m from the camera, "
                                                           f"< min_camera_height {config.min_camera_height}")
    if config.max_tilt_deg is not None and plane.tilt_deg() > config.max_tilt_deg:
        return PlaneFit(None, IMPLAUSIBLE_PLANE, n, count,
                        f"plane normal {plane.tilt_deg():.1f} deg from the camera's up axis > max_tilt_deg "
                        f"{config.max_tilt_deg}")
    return PlaneFit(plane, None, n, count)


def _refit(points: np.ndarray, inliers: np.ndarray, centre: np.ndarray) -> Plane | None:
    """Least-squares plane through the inlier columns of ``points`` [4, N]: smallest singular vector of the scatter.

    The moments are taken about ``centre`` (near the data) so float32 sums lose no precision, and the
    inliers enter as 0/1 weights so no point is copied.
    """
    count = int(np.count_nonzero(inliers))
    if count < 3:
        return None
    q = points[:3] - centre.astype(np.float32)[:, None]  # [3, N]
    qw = q * inliers  # [3, N], outliers zeroed
    sums = qw.sum(axis=1, dtype=np.float64)  # [3]
    mean = sums / count
    scatter = (qw @ q.T).astype(np.float64) - count * np.outer(mean, mean)  # [3, 3], about the inliers' centroid
    _, s, vt = np.linalg.svd(scatter)
    if not s[1] > 1e-12 * max(s[0], 1e-300):  # collinear inliers
        return None
    normal = vt[2]
    return oriented_plane(normal, -float(normal @ (mean + centre)))
