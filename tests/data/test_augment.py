import numpy as np
import pytest

from gaft.data.augment import AugmentConfig, AugmentParams, apply_params, augment, sample_params, variant_id

IDENTITY = AugmentParams(
    flip=False, area=1.0, center=(0.5, 0.5), angle_deg=0.0, brightness=1.0, contrast=1.0, saturation=1.0, hue=0.0,
    blur_sigma=0.0,
)


@pytest.fixture
def rgb():
    rng = np.random.default_rng(0)
    return rng.integers(0, 256, size=(48, 64, 3), dtype=np.uint8)


def test_deterministic_and_different_across_variants_and_frames(rgb):
    a = augment(rgb, "log/0001", 3)
    assert a.dtype == np.uint8 and a.shape == rgb.shape
    assert np.array_equal(a, augment(rgb, "log/0001", 3))
    variants = [augment(rgb, "log/0001", v) for v in range(20)]
    assert all(not np.array_equal(variants[i], variants[j]) for i in range(20) for j in range(i))
    assert not np.array_equal(a, augment(rgb, "log/0002", 3))
    assert not np.array_equal(a, augment(rgb, "log/0001", 3, seed=1))
    with pytest.raises(ValueError, match="variant must be in"):
        augment(rgb, "log/0001", 20)


def test_parameters_stay_in_their_ranges():
    cfg = AugmentConfig()
    params = [sample_params(f"f{i}", v) for i in range(100) for v in range(20)]
    assert 0.45 < np.mean([p.flip for p in params]) < 0.55
    assert 0.17 < np.mean([p.blur_sigma > 0 for p in params]) < 0.23
    assert all(0.85 <= p.area <= 1.0 and abs(p.angle_deg) <= 5 and abs(p.hue) <= 0.02 for p in params)
    assert all(0.8 <= x <= 1.2 for p in params for x in (p.brightness, p.contrast, p.saturation))
    assert sample_params("f0", 0) == sample_params("f0", 0) and cfg.variants == 20
    assert variant_id("log/0001", 7) == "log/0001#aug07"


def test_identity_and_flip_are_exact(rgb):
    assert np.array_equal(apply_params(rgb, IDENTITY), rgb)
    flipped = AugmentParams(**{**IDENTITY.__dict__, "flip": True})
    assert np.array_equal(apply_params(rgb, flipped), rgb[:, ::-1])


def test_colour_ops_move_the_image_the_right_way():
    grey = np.full((8, 8, 3), 100, dtype=np.uint8)
    brighter = apply_params(grey, AugmentParams(**{**IDENTITY.__dict__, "brightness": 1.2}))
    assert np.all(brighter == 120)
    colour = np.zeros((8, 8, 3), dtype=np.uint8)
    colour[..., 0] = 200  # pure red
    desaturated = apply_params(colour, AugmentParams(**{**IDENTITY.__dict__, "saturation": 0.8}))
    assert desaturated[0, 0, 0] < 200 and desaturated[0, 0, 1] > 0
    hue = apply_params(colour, AugmentParams(**{**IDENTITY.__dict__, "hue": 0.02}))  # red → towards yellow
    assert hue[0, 0, 1] > 0 and hue[0, 0, 2] == 0
