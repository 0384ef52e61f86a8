"""Geometric priors M* from depth (docs/method.md §4): geometry, RANSAC ground plane, registered variants.

Importing this package registers the built-in variants (``proximity``, ``height_band``,
``fixed_plane``, ``depth_only``) in :data:`PRIORS` (:mod:`gaft.priors.registry`).
"""

from gaft.priors.geometry import Plane, plane_from_pose, proximity_map, signed_height
from gaft.priors.ransac import PlaneFit, RansacConfig, fit_ground_plane
from gaft.priors.registry import PRIORS
from gaft.priors.variants import (
    DepthOnly,
    FixedPlane,
    GeometricPrior,
    HeightBand,
    PriorResult,
    Proximity,
    build_prior,
    limit_blas_threads,
)

__all__ = [
    "PRIORS",
    "DepthOnly",
    "FixedPlane",
    "GeometricPrior",
    "HeightBand",
    "Plane",
    "PlaneFit",
    "PriorResult",
    "Proximity",
    "RansacConfig",
    "build_prior",
    "limit_blas_threads",
    "fit_ground_plane",
    "plane_from_pose",
    "proximity_map",
    "signed_height",
]
