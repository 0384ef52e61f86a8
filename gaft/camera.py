"""The pinhole camera of every image gaft reads or makes, and the crop box of the shared preprocessing.

OpenCV axes (x right, y down, z forward); pixel centres at integer coordinates, so pixel (u, v) looks
along ((u - cx)/fx, (v - cy)/fy, 1). The preprocessing (docs/method.md §3) cuts the bottom-centre square of side
c = min(crop, H, W) at x0 = (W - c) // 2, y0 = H - c and resizes it to ``size``; the camera of the
result is :meth:`Camera.crop_resize` of the source camera.

The two resizes of the preprocessing make two pixel grids, so there are two cameras of a result
(docs/method.md §3, §14 D3.3). Area interpolation (RGB) centres output pixel i on source coordinate
(i + 0.5)·c/size − 0.5; nearest neighbour (depth) copies source pixel :meth:`CropBox.nearest_sources`,
which for c = 2·size is 2i + 1, half a source pixel away. Back-projecting a depth map needs the camera
of the pixels it holds, ``crop_resize(box, "nearest")``; with the RGB camera instead, the height of a
flat ground point 5 m away is off by up to 6 mm.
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

    def nearest_sources(self) -> np.ndarray:
        """Source row (or column) inside the crop that nearest-neighbour resizing copies to each output one, [size].

        The source pixel whose centre is nearest the output pixel's centre, floor((i + 0.5)·side/size) in
        integer arithmetic (ties go to the later pixel, as OpenCV's ``INTER_NEAREST_EXACT``). The crop is
        square, so rows and columns share it.
        """
        return nearest_sources(self.side, self.size)

    def nearest_offset(self) -> float:
        """k of the depth grid: output pixel i holds source pixel ≈ k + i·side/size (least squares, fixed slope).

        Exact when side/size is an integer (k = floor(side/size / 2): 1 for 448 → 224, 0 for no resize);
        otherwise the copied pixels are not evenly spaced and lie within half a source pixel of the line.
        """
        i = np.arange(self.size, dtype=np.float64)
        return float(np.mean(self.nearest_sources() - i * (self.side / self.size)))


def crop_box(height: int, width: int, size: int = 224, crop: int = 448) -> CropBox:
    """Bottom-centre square crop of side ``min(crop, height, width)``."""
    side = min(crop, height, width)
    return CropBox(x0=(width - side) // 2, y0=height - side, side=side, size=size)


@lru_cache(maxsize=64)
def _nearest_sources(side: int, size: int) -> np.ndarray:
    i = np.arange(size, dtype=np.int64)
    out = np.minimum((2 * i + 1) * side // (2 * size), side - 1)  # floor((i + 0.5) · side / size), exactly
    out.flags.writeable = False
    return out


def nearest_sources(side: int, size: int) -> np.ndarray:
    """See :meth:`CropBox.nearest_sources` (read-only, cached)."""
    return _nearest_sources(int(side), int(size))


SAMPLINGS = ("area", "nearest")


@dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics in pixels and the image size they belong to."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def shape(self) -> tuple[int, int]:
        """(height, width), as an image array of this camera is shaped."""
        return self.height, self.width

    def crop_box(self, size: int = 224, crop: int = 448) -> CropBox:
        """The preprocessing's crop window in this camera's image."""
        return crop_box(self.height, self.width, size=size, crop=crop)

    def crop_resize(self, box: CropBox, sampling: str = "area") -> Camera:
        """Camera of the cropped image resized by ``sampling`` (s = size / side).

        ``area`` (RGB): the pixel-centre convention, c' = s·(c − x0 + 0.5) − 0.5. ``nearest`` (depth): the
        camera of the source pixels the resize copies, c' = s·(c − x0 − k) with k =
        :meth:`CropBox.nearest_offset`, so every depth value is back-projected along the ray it was measured
        on (exactly when side/size is an integer).
        """
        if sampling not in SAMPLINGS:
            raise ValueError(f"sampling must be one of {', '.join(SAMPLINGS)}, got {sampling!r}")
        s = box.scale
        if sampling == "area":
            cx, cy = s * (self.cx - box.x0 + 0.5) - 0.5, s * (self.cy - box.y0 + 0.5) - 0.5
        else:
            k = box.nearest_offset()
            cx, cy = s * (self.cx - box.x0 - k), s * (self.cy - box.y0 - k)
        return Camera(fx=s * self.fx, fy=s * self.fy, cx=cx, cy=cy, width=box.size, height=box.size)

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
