"""The pinhole camera of every image gaft reads or makes, and the crop box of the shared preprocessing.

OpenCV axes (x right, y down, z forward); pixel centres at integer coordinates, so pixel (u, v) looks
along ((u - cx)/fx, (v - cy)/fy, 1). The preprocessing (docs/method.md §3) cuts the bottom-centre square of side
c = min(crop, H, W) at x0 = (W - c) // 2, y0 = H - c and resizes it to ``size``; the camera of the
result is :meth:`Camera.crop_resize` of the source camera.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np


@dataclass(frozen=True)
class CropBox:
    """Crop window in the source image and the output size it is resized to."""

    x0: int
    y0: int
    side: int
    size: int

    @property
    def scale(self) -> float:
        return self.size / self.side


def crop_box(height: int, width: int, size: int = 224, crop: int = 448) -> CropBox:
    """Bottom-centre square crop of side ``min(crop, height, width)``."""
    side = min(crop, height, width)
    return CropBox(x0=(width - side) // 2, y0=height - side, side=side, size=size)


@dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics in pixels and the image size they belong to."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @classmethod
    def from_matrix(cls, K: np.ndarray | list, width: int, height: int) -> Camera:
        """From a row-major 3x3 matrix (skew ignored)."""
        K = np.asarray(K, dtype=np.float64).reshape(3, 3)
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(width), int(height))

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def shape(self) -> tuple[int, int]:
        """(height, width), as an image array of this camera is shaped."""
        return self.height, self.width

    def crop_box(self, size: int = 224, crop: int = 448) -> CropBox:
        """The preprocessing's crop window in this camera's image."""
        return crop_box(self.height, self.width, size=size, crop=crop)

    def crop_resize(self, box: CropBox) -> Camera:
        """Camera of the cropped, resized image (pixel-centre convention, s = size / side)."""
        s = box.scale
        return Camera(
            fx=s * self.fx,
            fy=s * self.fy,
            cx=s * (self.cx - box.x0 + 0.5) - 0.5,
            cy=s * (self.cy - box.y0 + 0.5) - 0.5,
            width=box.size,
            height=box.size,
        )

    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-column x/z ([W]) and per-row y/z ([H]) of the pixel rays, float32 (read-only, cached)."""
        return _rays(float(self.fx), float(self.fy), float(self.cx), float(self.cy), int(self.height),
                     int(self.width))

    def check(self, shape: tuple[int, ...], what: str = "image") -> None:
        """Raise when an image of ``shape`` ([H, W, ...]) was not taken by this camera."""
        if tuple(shape[:2]) != self.shape:
            raise ValueError(f"{what} is {shape[1]}x{shape[0]} but its camera is {self.width}x{self.height}")

    def as_json(self) -> dict:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, "width": self.width,
                "height": self.height}


@lru_cache(maxsize=64)
def _rays(fx: float, fy: float, cx: float, cy: float, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    rx = ((np.arange(width, dtype=np.float64) - cx) / fx).astype(np.float32)  # [W]
    ry = ((np.arange(height, dtype=np.float64) - cy) / fy).astype(np.float32)  # [H]
    rx.flags.writeable = False
    ry.flags.writeable = False
    return rx, ry
