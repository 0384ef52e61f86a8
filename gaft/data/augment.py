"""Fixed augmented variants of positive hazard frames (docs/method.md §9), OpenCV/NumPy only.

Each positive frame gets ``variants`` (20) fixed variants. Variant v of frame f is a deterministic
function of (seed, f, v): its parameters come from a generator seeded by a stable hash, so the cached
features of a variant never change between runs, machines or methods.

Order (documented because it changes the result):

1. :func:`augment` on the full RGB frame as read from disk, in this order: one affine warp (scale-crop
   of 0.85–1.0 of the area, rotation ±5°, horizontal flip with p = 0.5; bilinear, reflected border),
   then brightness, contrast, saturation (factors in 1 ± 0.2), hue (± 0.02 of the hue circle),
   then Gaussian blur with p = 0.2;
2. the shared :func:`gaft.data.preprocess.preprocess` (bottom-centre crop, resize to 224);
3. :func:`gaft.data.preprocess.normalize_rgb`.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class AugmentConfig:
    """Ranges of the positive-frame augmentation (defaults: docs/method.md §9)."""

    variants: int = 20
    flip_p: float = 0.5
    area: tuple[float, float] = (0.85, 1.0)  # fraction of the frame's area kept by the crop
    rotation_deg: float = 5.0
    brightness: float = 0.2
    contrast: float = 0.2
    saturation: float = 0.2
    hue: float = 0.02  # fraction of the hue circle
    blur_p: float = 0.2
    blur_sigma: tuple[float, float] = (0.1, 2.0)  # pixels


@dataclass(frozen=True)
class AugmentParams:
    """The drawn parameters of one variant."""

    flip: bool
    area: float
    center: tuple[float, float]  # crop centre as a fraction of the free range (0..1, 0..1)
    angle_deg: float
    brightness: float
    contrast: float
    saturation: float
    hue: float
    blur_sigma: float  # 0 = no blur


def variant_id(frame_id: str, variant: int) -> str:
    """Frame id of a variant row in a feature file (its ``source`` is ``frame_id``)."""
    return f"{frame_id}#aug{variant:02d}"


def _generator(frame_id: str, variant: int, seed: int) -> np.random.Generator:
    digest = hashlib.sha256(f"{seed}\x00{frame_id}\x00{variant}".encode()).digest()  # stable, unlike hash()
    return np.random.default_rng(int.from_bytes(digest[:16], "little"))


def sample_params(frame_id: str, variant: int, seed: int = 0, config: AugmentConfig = AugmentConfig()) -> AugmentParams:
    """Parameters of variant ``variant`` of ``frame_id``; every draw happens, so adding a range never shifts others."""
    if not 0 <= variant < config.variants:
        raise ValueError(f"variant must be in [0, {config.variants}), got {variant}")
    u = _generator(frame_id, variant, seed).random(11)
    lo, hi = config.area
    blur = u[9] < config.blur_p
    s_lo, s_hi = config.blur_sigma
    return AugmentParams(
        flip=bool(u[0] < config.flip_p),
        area=float(lo + (hi - lo) * u[1]),
        center=(float(u[2]), float(u[3])),
        angle_deg=float(config.rotation_deg * (2 * u[4] - 1)),
        brightness=float(1 + config.brightness * (2 * u[5] - 1)),
        contrast=float(1 + config.contrast * (2 * u[6] - 1)),
        saturation=float(1 + config.saturation * (2 * u[7] - 1)),
        hue=float(config.hue * (2 * u[8] - 1)),
        blur_sigma=float(s_lo + (s_hi - s_lo) * u[10]) if blur else 0.0,
    )


def _gray(x: np.ndarray) -> np.ndarray:
    return x @ np.array([0.299, 0.587, 0.114], dtype=np.float32)  # [H, W]


def apply_params(rgb: np.ndarray, p: AugmentParams) -> np.ndarray:
    """Apply drawn parameters to uint8 RGB [H, W, 3] → uint8 RGB [H, W, 3] of the same size."""
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"augment expects uint8 RGB [H, W, 3], got {rgb.dtype} {rgb.shape}")
    h, w = rgb.shape[:2]
    # Geometry as one inverse map (output pixel → source pixel), so the frame is interpolated once:
    # src = c + R(θ) · s · F · (dst − o), o the output centre, c the crop centre, s = √area, F the flip.
    s = np.sqrt(p.area)
    cw, ch = s * w, s * h
    cx = -0.5 + cw / 2 + p.center[0] * (w - cw)
    cy = -0.5 + ch / 2 + p.center[1] * (h - ch)
    t = np.deg2rad(p.angle_deg)
    rot = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    lin = rot @ np.diag([-s if p.flip else s, s])
    o = np.array([(w - 1) / 2, (h - 1) / 2])
    shift = np.array([cx, cy]) - lin @ o
    warp = np.hstack([lin, shift[:, None]])
    out = cv2.warpAffine(
        rgb, warp, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REFLECT_101
    )
    x = out.astype(np.float32) / 255.0
    x = np.clip(x * p.brightness, 0, 1)
    m = float(_gray(x).mean())
    x = np.clip((x - m) * p.contrast + m, 0, 1)
    g = _gray(x)[..., None]
    x = np.clip((x - g) * p.saturation + g, 0, 1)
    if p.hue:
        hsv = cv2.cvtColor(x, cv2.COLOR_RGB2HSV)  # float input: H in [0, 360)
        hsv[..., 0] = np.mod(hsv[..., 0] + 360.0 * p.hue, 360.0)
        x = np.clip(cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB), 0, 1)
    if p.blur_sigma > 0:
        x = cv2.GaussianBlur(x, (0, 0), sigmaX=p.blur_sigma, borderType=cv2.BORDER_REFLECT_101)
    return np.clip(np.rint(x * 255.0), 0, 255).astype(np.uint8)


def augment(
    rgb: np.ndarray, frame_id: str, variant: int, seed: int = 0, config: AugmentConfig = AugmentConfig()
) -> np.ndarray:
    """Variant ``variant`` of the full frame ``rgb`` (uint8 [H, W, 3]) of ``frame_id`` → uint8 [H, W, 3].

    Apply before the shared preprocessing (see the module docstring for the order).
    """
    return apply_params(rgb, sample_params(frame_id, variant, seed, config))
