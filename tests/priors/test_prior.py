import json
import math
import pickle

import numpy as np
import pytest
from rgbd_fixtures import NATIVE, VGA, Box, Scene, render

from gaft.data.frame_prior import compute_prior
from gaft.data.preprocess import preprocess
from gaft.priors import PRIORS, build_prior, plane_from_pose
from gaft.priors.geometry import min_positive_depth

EPS, E_MAX, LAM, D_MAX = 0.05, 0.5, 0.3, 5.0
SCENE = Scene(camera_height=0.4, pitch_deg=25.0,
              boxes=[Box(-0.25, 0.25, 1.3, 1.7, 0.2), Box(0.5, 0.8, 2.5, 2.8, 0.7)])  # one too tall for the band


def eq1_truth(depth, height, lam=LAM):
    """Eq. 1 from the true geometry, and the pixels where a 5 mm or 1 cm error cannot flip an indicator."""
    valid = depth > 0
    d_min = depth[valid].min()
    with np.errstate(invalid="ignore"):
        band = (height > EPS) & (height < E_MAX)
        safe = (np.abs(height - EPS) > 5e-3) & (np.abs(height - E_MAX) > 5e-3) & (np.abs(depth - D_MAX) > 1e-2)
    truth = np.where(valid & band & (depth < D_MAX), np.exp(-lam * (depth - d_min)), 0.0)
    return truth, safe & valid


def angle_deg(a, b) -> float:
    return math.degrees(math.acos(min(1.0, float(np.dot(a, b)))))


def test_registry_has_the_variants():
    assert {"proximity", "height_band", "fixed_plane", "depth_only"} <= set(PRIORS.names())


def test_eq1_on_analytic_scene():
    r = render(SCENE, NATIVE, 224, 224)
    result = build_prior("proximity")(r.depth.astype(np.float32), NATIVE, "f")
    truth_plane = plane_from_pose(0.4, 25.0)
    assert result.ok
    assert abs(result.plane.offset - truth_plane.offset) < 1e-3
    assert angle_deg(result.plane.normal, truth_plane.normal) < 0.1
    seen = r.depth > 0
    assert np.nanmax(np.abs(result.height - r.height)[seen]) < 5e-3
    assert np.isnan(result.height[~seen]).all()
    truth, safe = eq1_truth(r.depth, r.height)
    check = safe & ~r.edge
    assert check.sum() > 0.7 * 224 * 224
    assert np.abs(result.prior - truth)[check].max() < 1e-3
    assert result.prior[(r.surface == 1) & check & (r.height > 0.06)].min() > 0.5  # the near box lights up...
    assert result.prior[(r.surface == 2) & check & (r.height > 0.55)].max() == 0  # ...the tall one only below e_max
    np.testing.assert_array_equal(result.valid, seen.astype(np.float32))
    assert result.prior.dtype == np.float32 and 0 <= result.prior.min() and result.prior.max() <= 1


def test_full_pipeline_from_vga():
    r = render(SCENE, VGA, 480, 640)
    pre, result = compute_prior(build_prior("proximity"), r.rgb(), r.depth.astype(np.float32), VGA, "f")
    assert pre.rgb.shape == (224, 224, 3) and result.prior.shape == result.valid.shape == (224, 224)
    truth_plane = plane_from_pose(0.4, 25.0)
    assert abs(result.plane.offset - truth_plane.offset) < 1e-3
    assert angle_deg(result.plane.normal, truth_plane.normal) < 0.1
    # The true height of each output pixel is that of the source pixel nearest-neighbour sampling picked.
    height = preprocess(depth=r.height.astype(np.float32)).depth
    edge = preprocess(depth=r.edge.astype(np.float32)).depth > 0
    check = (pre.depth > 0) & ~edge
    assert np.abs(result.height - height)[check].max() < 5e-3


def test_projection_lands_on_the_same_pixel_after_preprocess():
    points = np.array([[0.3, 0.4, 2.0], [-0.5, 0.2, 1.5], [0.05, 0.3, 1.2]])  # camera frame, metres
    u = VGA.fx * points[:, 0] / points[:, 2] + VGA.cx
    v = VGA.fy * points[:, 1] / points[:, 2] + VGA.cy
    yy, xx = np.mgrid[0:480, 0:640]
    for ui, vi, p in zip(u, v, points):
        blob = np.exp(-((xx - ui) ** 2 + (yy - vi) ** 2) / (2 * 2.0**2))  # centred on the projection
        rgb = np.repeat((blob * 255).round().astype(np.uint8)[..., None], 3, axis=2)
        pre = preprocess(rgb, None, VGA)
        k = pre.rgb_camera  # the area-resized RGB image's own camera (pixel-centre convention)
        expected = (k.fx * p[0] / p[2] + k.cx, k.fy * p[1] / p[2] + k.cy)
        w = pre.rgb[..., 0].astype(np.float64)
        oy, ox = np.mgrid[0:224, 0:224]
        centroid = ((w * ox).sum() / w.sum(), (w * oy).sum() / w.sum())
        assert abs(centroid[0] - expected[0]) < 0.5 and abs(centroid[1] - expected[1]) < 0.5


def test_depth_camera_is_the_camera_of_the_pixels_nearest_neighbour_copied():
    """448 → 224 copies source pixel 2i + 1; the depth camera must look along that pixel's ray, not 2i + 0.5's."""
    from gaft.camera import crop_box
    from gaft.priors.geometry import signed_height

    box = crop_box(480, 640)
    np.testing.assert_array_equal(box.nearest_sources(), 2 * np.arange(224) + 1)
    assert box.nearest_offset() == 1.0
    scene = Scene(camera_height=0.4, pitch_deg=20.0, boxes=[])
    r = render(scene, VGA, 480, 640)
    pre = preprocess(depth=r.depth.astype(np.float32), camera=VGA)
    sources = box.nearest_sources()
    np.testing.assert_array_equal(pre.depth, r.depth[np.ix_(box.y0 + sources, box.x0 + sources)].astype(np.float32))
    plane = plane_from_pose(0.4, 20.0)
    near = (pre.depth > 0) & (pre.depth < D_MAX)
    assert near.sum() > 0.5 * 224 * 224 and pre.depth[near].max() > 4.5
    # flat ground is at height 0 to float32 rounding (with the RGB camera: up to 4 mm at this focal length)
    assert np.abs(signed_height(pre.depth, pre.camera, plane)[near]).max() < 1e-5
    assert np.abs(signed_height(pre.depth, pre.rgb_camera, plane)[near]).max() > 2e-3
    # the RGB camera keeps the pixel-centre convention: a quarter output pixel from the depth grid at 448 → 224
    assert pre.rgb_camera.cx - pre.camera.cx == pytest.approx(0.25) and pre.rgb_camera.fx == pre.camera.fx
    assert pre.rgb_camera.cx == pytest.approx(0.5 * (VGA.cx - box.x0 + 0.5) - 0.5)


@pytest.mark.parametrize(("side", "size"), [(448, 224), (224, 224), (672, 224), (240, 224), (120, 224), (448, 42)])
def test_nearest_sources_and_their_camera(side, size):
    """Nearest-neighbour source pixels match OpenCV's INTER_NEAREST_EXACT; the depth camera's rays are theirs."""
    import cv2

    from gaft.camera import Camera, CropBox

    box = CropBox(0, 0, side, size)
    sources = box.nearest_sources()
    i = np.arange(size)
    assert (np.abs(sources + 0.5 - (i + 0.5) * side / size) <= 0.5).all()  # the nearest centre
    image = np.random.default_rng(0).random((side, side)).astype(np.float32)
    if (side, size) != (448, 42):  # OpenCV's fixed-point scale rounds some of these ratios differently
        np.testing.assert_array_equal(image[np.ix_(sources, sources)],
                                      cv2.resize(image, (size, size), interpolation=cv2.INTER_NEAREST_EXACT))
    camera = Camera(fx=300.0, fy=300.0, cx=side / 2 - 0.3, cy=side / 2 + 0.2, width=side, height=side)
    depth_camera = camera.crop_resize(box, "nearest")
    # column i of the depth map looks where source column sources[i] does, within half a source pixel (exact for
    # integer ratios); the RGB camera is off by (side / size - 1) / 2 source pixels for even ratios
    ray = (i - depth_camera.cx) / depth_camera.fx
    source_ray = (sources - camera.cx) / camera.fx
    error = np.abs(ray - source_ray) * camera.fx  # in source pixels
    assert error.max() <= (1e-9 if side % size == 0 else 0.5)
    if side % size == 0:
        k = side // size
        assert box.nearest_offset() == k // 2


def test_variants_follow_their_definitions():
    r = render(SCENE, NATIVE, 224, 224)
    depth = r.depth.astype(np.float32)
    valid = depth > 0
    band = build_prior("height_band")(depth, NATIVE, "f")
    truth, safe = eq1_truth(r.depth, r.height, lam=0.0)
    assert set(np.unique(band.prior)) == {0.0, 1.0}
    assert np.array_equal(band.prior[safe & ~r.edge], truth[safe & ~r.edge])
    only = build_prior("depth_only")(depth, NATIVE, "f")
    assert only.height is None and only.plane is None
    expected = np.where(valid & (depth < D_MAX), np.exp(-LAM * (depth - depth[valid].min())), 0)
    np.testing.assert_allclose(only.prior, expected, atol=1e-6)
    fixed = build_prior("fixed_plane", camera_height=0.4, pitch_deg=25.0)(depth, NATIVE, "f")
    ransac = build_prior("proximity")(depth, NATIVE, "f")
    check = safe & ~r.edge
    assert np.abs(fixed.prior - ransac.prior)[check].max() < 1e-3
    tilted = build_prior("fixed_plane", camera_height=0.4, pitch_deg=35.0)(depth, NATIVE, "f")
    assert np.abs(tilted.prior - ransac.prior).max() > 0.5  # a wrong mount gives a different prior


def test_failed_frame_gives_zero_valid_and_nan_inf_are_invalid():
    depth = render(SCENE, NATIVE, 224, 224).depth.astype(np.float32)
    prior = build_prior("proximity")
    empty = prior(np.zeros_like(depth), NATIVE, "f")
    assert empty.failure == "no_valid_depth" and not empty.valid.any() and not empty.prior.any()
    hidden = depth.copy()
    hidden[-40:] = 0
    result = prior(hidden, NATIVE, "f")
    assert result.failure == "too_few_seed_points" and result.valid.max() == 0 and result.height is None
    dirty = depth.copy()
    dirty[:40:2] = np.nan
    dirty[1:40:2] = np.inf
    result = prior(dirty, NATIVE, "f")
    assert result.ok and np.isfinite(result.prior).all() and result.valid[:40].max() == 0
    assert min_positive_depth(dirty) == depth[40:][depth[40:] > 0].min()


def test_determinism_params_and_pickling():
    rng = np.random.default_rng(0)
    depth = render(SCENE, NATIVE, 224, 224).depth.astype(np.float32)
    depth *= 1 + rng.normal(0, 0.01, depth.shape).astype(np.float32)
    prior = build_prior("proximity", seed=5, iterations=32)
    a = prior(depth, NATIVE, "frame_a")
    params = json.loads(json.dumps(prior.params()))
    assert params["name"] == "proximity" and params["seed"] == 5 and params["iterations"] == 32
    rebuilt = build_prior(params.pop("name"), **params)
    assert rebuilt.params() == prior.params()
    clone = pickle.loads(pickle.dumps(prior))
    np.testing.assert_array_equal(clone(depth, NATIVE, "frame_a").prior, a.prior)
    assert rebuilt(depth, NATIVE, "frame_a").plane == a.plane
    assert build_prior("proximity", seed=6, iterations=32)(depth, NATIVE, "frame_a").plane != a.plane
    assert prior(depth, NATIVE, "frame_b").plane != a.plane


@pytest.mark.parametrize("name, params, key", [
    ("proximity", {"epsilon": 0.5, "e_max": 0.5}, "'e_max'"),
    ("proximity", {"lam": -0.1}, "'lam'"),
    ("proximity", {"d_max": 0}, "'d_max'"),
    ("proximity", {"seed_rows_frac": 0}, "'seed_rows_frac'"),
    ("proximity", {"seed_rows_frac": 1.01}, "'seed_rows_frac'"),
    ("proximity", {"iterations": 0}, "'iterations'"),
    ("proximity", {"min_inlier_frac": "a lot"}, "'min_inlier_frac'"),
    ("height_band", {"epsilon": float("nan")}, "'epsilon'"),
    ("fixed_plane", {"camera_height": 0}, "'camera_height'"),
    ("fixed_plane", {"pitch_deg": 95}, "'pitch_deg'"),
    ("depth_only", {"seed": 1.5}, "'seed'"),
    ("proximity", {"lamda": 0.3}, r"unknown parameter\(s\) \['lamda'\] for prior 'proximity'"),
    ("depth_only", {"e_max": 0.3}, r"unknown parameter\(s\) \['e_max'\]"),
])
def test_parameter_errors_name_the_key(name, params, key):
    with pytest.raises(ValueError, match=key):
        build_prior(name, **params)
