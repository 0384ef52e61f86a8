import math
import subprocess
import sys

import numpy as np
import pytest
from rgbd_fixtures import NATIVE, Box, Scene, render

from gaft.priors.geometry import plane_from_pose
from gaft.priors.ransac import (
    IMPLAUSIBLE_PLANE,
    LOW_INLIER_FRACTION,
    NO_VALID_DEPTH,
    TOO_FEW_SEED_POINTS,
    RansacConfig,
    _count_rows,
    fit_ground_plane,
    frame_rng,
)


def angle_deg(a, b) -> float:
    return math.degrees(math.acos(min(1.0, float(np.dot(a, b)))))


@pytest.mark.parametrize("height, pitch, roll", [(0.4, 25.0, 0.0), (0.32, 35.0, 0.0), (0.5, 18.0, 6.0)])
def test_recovers_analytic_plane(height, pitch, roll):
    scene = Scene(camera_height=height, pitch_deg=pitch, roll_deg=roll, boxes=[Box(-0.3, 0.3, 1.0, 1.3, 0.25)])
    depth = render(scene, NATIVE, 224, 224).depth.astype(np.float32)
    fit = fit_ground_plane(depth, NATIVE, RansacConfig(), seed=0, frame_id="f")
    truth = plane_from_pose(height, pitch, roll)
    assert fit.ok, fit.detail
    assert abs(fit.plane.offset - truth.offset) < 1e-3
    assert angle_deg(fit.plane.normal, truth.normal) < 0.1
    assert fit.plane.offset > 0  # camera origin on the positive side


def test_noisy_plane_with_outliers():
    rng = np.random.default_rng(3)
    depth = render(Scene(), NATIVE, 224, 224).depth.astype(np.float32)
    depth *= 1 + rng.normal(0, 0.002, depth.shape).astype(np.float32)  # 2 mm per metre
    bush = rng.random(depth.shape) < 0.2
    depth[bush] *= rng.uniform(0.6, 0.85, depth.shape).astype(np.float32)[bush]  # 20% points off the ground
    fit = fit_ground_plane(depth, NATIVE, RansacConfig(), seed=0, frame_id="noisy")
    truth = plane_from_pose(0.4, 25.0)
    assert fit.ok and 0.5 < fit.inlier_fraction < 0.9
    assert abs(fit.plane.offset - truth.offset) < 3e-3 and angle_deg(fit.plane.normal, truth.normal) < 0.5


def test_failure_reasons():
    depth = render(Scene(), NATIVE, 224, 224).depth.astype(np.float32)
    cfg = RansacConfig()
    assert fit_ground_plane(np.zeros_like(depth), NATIVE, cfg, 0, "f").failure == NO_VALID_DEPTH
    few = depth.copy()
    few[-40:] = 0  # the robot's own body hides the seed rows
    few[-1, :20] = depth[-1, :20]
    fit = fit_ground_plane(few, NATIVE, cfg, 0, "f")
    assert fit.failure == TOO_FEW_SEED_POINTS and fit.seed_points == 20 and not fit.ok
    rng = np.random.default_rng(0)
    bush = depth.copy()
    bush[-40:] = rng.uniform(0.3, 1.5, (40, 224))  # no ground in the seed rows: scattered foliage
    assert fit_ground_plane(bush, NATIVE, cfg, 0, "f").failure == LOW_INLIER_FRACTION
    wall = depth.copy()
    wall[-40:] = 0.6  # a fronto-parallel wall fills the seed rows
    fit = fit_ground_plane(wall, NATIVE, cfg, 0, "f")
    assert fit.failure == IMPLAUSIBLE_PLANE
    assert fit_ground_plane(wall, NATIVE, RansacConfig(max_tilt_deg=None), 0, "f").ok


def test_deterministic_per_seed_and_frame_id():
    rng = np.random.default_rng(1)
    depth = render(Scene(), NATIVE, 224, 224).depth.astype(np.float32)
    depth *= 1 + rng.normal(0, 0.01, depth.shape).astype(np.float32)
    cfg = RansacConfig(iterations=16)
    a = fit_ground_plane(depth, NATIVE, cfg, 7, "frame_a")
    assert a == fit_ground_plane(depth, NATIVE, cfg, 7, "frame_a")
    assert a != fit_ground_plane(depth, NATIVE, cfg, 8, "frame_a")
    assert a != fit_ground_plane(depth, NATIVE, cfg, 7, "frame_b")


def test_frame_rng_is_stable_across_processes():
    code = "from gaft.priors.ransac import frame_rng; print(frame_rng(3, 'frame_0042').integers(0, 10**9, 4).tolist())"
    outputs = {subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                              env={"PYTHONHASHSEED": str(s), "PATH": ""}).stdout for s in (1, 2)}
    assert outputs == {str(frame_rng(3, "frame_0042").integers(0, 10**9, 4).tolist()) + "\n"}


def test_count_rows_matches_count_nonzero():
    mask = np.random.default_rng(0).random((37, 2040)) < 0.9
    np.testing.assert_array_equal(_count_rows(mask), np.count_nonzero(mask, axis=1))


@pytest.mark.parametrize("key, value", [("seed_rows_frac", 0.0), ("seed_rows_frac", 1.5), ("iterations", 0),
                                        ("iterations", 2.5), ("inlier_threshold", 0), ("min_inlier_frac", 1.2),
                                        ("min_seed_points", 2), ("max_tilt_deg", 0),
                                        ("min_camera_height", -0.1)])
def test_config_validation_names_the_key(key, value):
    with pytest.raises(ValueError, match=f"'{key}'"):
        RansacConfig(**{key: value}).validate()
