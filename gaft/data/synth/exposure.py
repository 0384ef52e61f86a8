"""The camera's response: lens vignetting, sensor grain and the filmic tone curve to 8-bit sRGB."""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from gaft.camera import Camera
from gaft.data.synth.raycast import camera_rays, coarse_rays

F32 = np.float32


@lru_cache(maxsize=8)
def vignette(cam: Camera, coarse: bool = False) -> np.ndarray:
    """Lens falloff [H*W] (or on the coarse grid [h*w]): cos⁴-like in the ray's angle."""
    d = coarse_rays(cam) if coarse else camera_rays(cam)
    return (1.0 / (1.0 + 0.35 * (d[0] ** 2 + d[1] ** 2)) ** 2).astype(F32)


@lru_cache(maxsize=1)
def tone_lut() -> np.ndarray:
    """Linear exposure-scaled radiance (quantised to 1/1024) → 8-bit sRGB through a soft filmic shoulder."""
    x = np.arange(4096, dtype=np.float64) / 1024.0
    y = 1.0 - np.exp(-1.6 * x)
    y = np.where(y <= 0.0031308, 12.92 * y, 1.055 * np.power(y, 1 / 2.4) - 0.055)
    return np.clip(np.round(y * 255.0), 0, 255).astype(np.uint8)


@lru_cache(maxsize=1)
def grain() -> np.ndarray:
    """Sensor grain [2048, 2048] int16 in 1/1024 units, in 2×2 blocks; frames read random windows of it."""
    rng = np.random.default_rng(7)
    half = np.round(rng.normal(0.0, 1.0, (1024, 1024)) * 3).astype(np.int16)
    return np.ascontiguousarray(half.repeat(2, 0).repeat(2, 1))
