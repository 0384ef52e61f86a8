"""Prior variants registered in ``gaft.priors`` (docs/method.md §4): proximity, height_band, fixed_plane, depth_only.

Every variant is a small picklable object with a common call::

    result = prior(depth, camera, frame_id)   # depth [224, 224] float32 metres, already preprocessed

and ``params()``, a JSON-serialisable dict (name and every parameter) that identifies a cache of
priors. Reading and preprocessing a frame first is the data layer's work (``gaft.data.frame_prior``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gaft.camera import Camera
from gaft.priors.geometry import Plane, min_positive_depth, plane_from_pose, proximity_map, signed_height
from gaft.priors.ransac import NO_VALID_DEPTH, RansacConfig, fit_ground_plane
from gaft.priors.registry import PRIORS


@dataclass
class PriorResult:
    prior: np.ndarray  # [H, W] float32 in [0, 1]: M*
    valid: np.ndarray  # [H, W] float32 {0, 1}: W_valid, 0 everywhere when the frame failed
    height: np.ndarray | None  # [H, W] float32 ê (NaN where depth is invalid), None without a plane
    failure: str | None  # reason code when the frame's prior is invalid
    plane: Plane | None
    detail: str = ""

    @property
    def ok(self) -> bool:
        return self.failure is None


def _failed(shape: tuple[int, int], reason: str, detail: str = "") -> PriorResult:
    zeros = np.zeros(shape, dtype=np.float32)
    return PriorResult(zeros, zeros.copy(), None, reason, None, detail)


def _check(key: str, ok: bool, expected: str, value) -> None:
    if not ok:
        raise ValueError(f"prior parameter {key!r} must be {expected}, got {value!r}")


def _finite(value) -> bool:
    return isinstance(value, (int, float, np.number)) and not isinstance(value, bool) and math.isfinite(value)


class GeometricPrior:
    """Base of the variants: Eq. 1 with a plane from :meth:`plane`, parameters validated at construction."""

    name = "base"
    uses_height = True

    def __init__(self, epsilon: float = 0.05, e_max: float = 0.5, lam: float = 0.3, d_max: float = 5.0,
                 seed: int = 0) -> None:
        for key, value in (("epsilon", epsilon), ("e_max", e_max), ("lam", lam), ("d_max", d_max)):
            _check(key, _finite(value), "a finite number", value)
        _check("e_max", e_max > epsilon, f"> epsilon ({epsilon}): the height band epsilon < ê < e_max", e_max)
        _check("lam", lam >= 0, ">= 0 (decay per metre)", lam)
        _check("d_max", d_max > 0, "> 0 (metres)", d_max)
        _check("seed", isinstance(seed, (int, np.integer)) and not isinstance(seed, bool), "an integer", seed)
        self.epsilon, self.e_max, self.lam, self.d_max = float(epsilon), float(e_max), float(lam), float(d_max)
        self.seed = int(seed)

    def params(self) -> dict:
        """Name and every parameter (JSON-serialisable); two caches mix only if these are equal."""
        return {"name": self.name, "epsilon": self.epsilon, "e_max": self.e_max, "lam": self.lam,
                "d_max": self.d_max, "seed": self.seed}

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.params().items() if k != "name")
        return f"{type(self).__name__}({args})"

    def plane(self, depth: np.ndarray, camera: Camera, frame_id: str) -> tuple[Plane | None, str | None, str]:
        """(plane, failure reason, detail) of a frame."""
        raise NotImplementedError

    def __call__(self, depth: np.ndarray, camera: Camera, frame_id: str) -> PriorResult:
        """M* of a preprocessed depth map [H, W] float32 metres (0 invalid) with its camera (after the crop)."""
        if depth.ndim != 2:
            raise ValueError(f"depth must be [H, W], got shape {depth.shape}")
        camera.check(depth.shape, "depth map")
        depth = np.ascontiguousarray(depth, dtype=np.float32)
        d_min = min_positive_depth(depth)
        if d_min is None:
            return _failed(depth.shape, NO_VALID_DEPTH, "no pixel has valid depth")
        valid = (depth > 0) & (depth < np.inf)  # [H, W] bool; NaN compares False
        height = None
        plane = None
        if self.uses_height:
            plane, failure, detail = self.plane(depth, camera, frame_id)
            if failure is not None:
                return _failed(depth.shape, failure, detail)
            height = signed_height(depth, camera, plane)
        prior = proximity_map(depth, valid, height, epsilon=self.epsilon, e_max=self.e_max, lam=self.lam,
                              d_max=self.d_max, d_min=d_min)
        return PriorResult(prior, valid.astype(np.float32), height, None, plane)


class _RansacPrior(GeometricPrior):
    def __init__(self, epsilon: float = 0.05, e_max: float = 0.5, lam: float = 0.3, d_max: float = 5.0,
                 seed_rows_frac: float = 0.15, iterations: int = 256, inlier_threshold: float = 0.02,
                 min_seed_points: int = 50, min_inlier_frac: float = 0.3, score_points: int = 512,
                 max_tilt_deg: float | None = 80.0, min_camera_height: float = 0.15,
                 seed: int = 0) -> None:
        super().__init__(epsilon=epsilon, e_max=e_max, lam=lam, d_max=d_max, seed=seed)
        for key, value in (("seed_rows_frac", seed_rows_frac), ("inlier_threshold", inlier_threshold),
                           ("min_inlier_frac", min_inlier_frac), ("min_camera_height", min_camera_height)):
            _check(key, _finite(value), "a finite number", value)
        self.ransac = RansacConfig(float(seed_rows_frac), iterations, float(inlier_threshold), min_seed_points,
                                   float(min_inlier_frac), score_points,
                                   None if max_tilt_deg is None else float(max_tilt_deg), float(min_camera_height))
        self.ransac.validate()

    def params(self) -> dict:
        r = self.ransac
        return {**super().params(), "seed_rows_frac": r.seed_rows_frac, "iterations": int(r.iterations),
                "inlier_threshold": r.inlier_threshold, "min_seed_points": int(r.min_seed_points),
                "min_inlier_frac": r.min_inlier_frac, "score_points": int(r.score_points),
                "max_tilt_deg": r.max_tilt_deg, "min_camera_height": r.min_camera_height}

    def plane(self, depth, camera, frame_id):
        fit = fit_ground_plane(depth, camera, self.ransac, self.seed, frame_id)
        return fit.plane, fit.failure, fit.detail


@PRIORS.register("proximity")
class Proximity(_RansacPrior):
    """Paper Eq. 1 with a RANSAC ground plane: near pixels a little above the ground."""

    name = "proximity"


@PRIORS.register("height_band")
class HeightBand(_RansacPrior):
    """Eq. 1 without the distance decay: every valid pixel in the height band (and nearer than d_max) is 1."""

    name = "height_band"

    def __init__(self, epsilon: float = 0.05, e_max: float = 0.5, d_max: float = 5.0, seed_rows_frac: float = 0.15,
                 iterations: int = 256, inlier_threshold: float = 0.02, min_seed_points: int = 50,
                 min_inlier_frac: float = 0.3, score_points: int = 512, max_tilt_deg: float | None = 80.0,
                 min_camera_height: float = 0.15, seed: int = 0) -> None:
        super().__init__(epsilon=epsilon, e_max=e_max, lam=0.0, d_max=d_max, seed_rows_frac=seed_rows_frac,
                         iterations=iterations, inlier_threshold=inlier_threshold, min_seed_points=min_seed_points,
                         min_inlier_frac=min_inlier_frac, score_points=score_points, max_tilt_deg=max_tilt_deg,
                         min_camera_height=min_camera_height, seed=seed)

    def params(self) -> dict:
        params = super().params()
        del params["lam"]
        return params


@PRIORS.register("fixed_plane")
class FixedPlane(GeometricPrior):
    """Eq. 1 with the ground plane of a known camera mount (height, pitch, roll) instead of RANSAC."""

    name = "fixed_plane"

    def __init__(self, camera_height: float = 0.4, pitch_deg: float = 20.0, roll_deg: float = 0.0,
                 epsilon: float = 0.05, e_max: float = 0.5, lam: float = 0.3, d_max: float = 5.0,
                 seed: int = 0) -> None:
        super().__init__(epsilon=epsilon, e_max=e_max, lam=lam, d_max=d_max, seed=seed)
        for key, value in (("camera_height", camera_height), ("pitch_deg", pitch_deg), ("roll_deg", roll_deg)):
            _check(key, _finite(value), "a finite number", value)
        _check("camera_height", camera_height > 0, "> 0 (metres above the ground)", camera_height)
        _check("pitch_deg", -90 < pitch_deg < 90, "in (-90, 90) degrees (positive looks down)", pitch_deg)
        _check("roll_deg", -90 < roll_deg < 90, "in (-90, 90) degrees", roll_deg)
        self.camera_height, self.pitch_deg, self.roll_deg = float(camera_height), float(pitch_deg), float(roll_deg)
        self._plane = plane_from_pose(self.camera_height, self.pitch_deg, self.roll_deg)

    def params(self) -> dict:
        return {**super().params(), "camera_height": self.camera_height, "pitch_deg": self.pitch_deg,
                "roll_deg": self.roll_deg}

    def plane(self, depth, camera, frame_id):
        return self._plane, None, ""


@PRIORS.register("depth_only")
class DepthOnly(GeometricPrior):
    """Distance decay of every valid pixel nearer than d_max; no ground plane, no height band."""

    name = "depth_only"
    uses_height = False

    def __init__(self, lam: float = 0.3, d_max: float = 5.0, seed: int = 0) -> None:
        super().__init__(lam=lam, d_max=d_max, seed=seed)

    def params(self) -> dict:
        return {"name": self.name, "lam": self.lam, "d_max": self.d_max, "seed": self.seed}


def build_prior(name: str = "proximity", **params) -> GeometricPrior:
    """A registered prior by name; an unknown parameter is an error naming it and listing the known ones."""
    import inspect

    factory = PRIORS.get(name)
    try:
        known = [p for p in inspect.signature(factory).parameters if p not in ("self", "args", "kwargs")]
    except (TypeError, ValueError):  # a plugin factory without a signature: let it check its own arguments
        known = None
    unknown = sorted(set(params) - set(known)) if known is not None else []
    if unknown:
        raise ValueError(f"unknown parameter(s) {unknown} for prior {name!r}; known: {', '.join(known)}")
    return factory(**params)


def limit_blas_threads(threads: int = 1) -> None:
    """Cap BLAS threads in this process (call once per loader or pool worker).

    The prior's matrix products are small ([K, 4] @ [4, M]); a multi-threaded BLAS spends more time
    waking threads than computing, and parallel workers oversubscribe the cores.
    """
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # optional: without it the environment variables OPENBLAS_NUM_THREADS etc. apply
        return
    threadpool_limits(limits=threads, user_api="blas")
