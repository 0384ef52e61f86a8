"""The one preprocessing function of both stages (SPEC §3).

Bottom-centre square crop of side c = min(crop, H, W) at x0 = (W - c) / 2, y0 = H - c, resized to
``size``: RGB with area interpolation, depth with nearest neighbour so that invalid zeros are never
averaged into valid depth. Intrinsics follow the crop and resize with the pixel-centre convention.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels (pixel centres at integer coordinates)."""

    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def from_matrix(cls, K: np.ndarray | list) -> Intrinsics:
        K = np.asarray(K, dtype=np.float64).reshape(3, 3)
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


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


def adjust_intrinsics(intrinsics: Intrinsics, box: CropBox) -> Intrinsics:
    """Intrinsics of the cropped, resized image (pixel-centre convention, s = size / side)."""
    s = box.scale
    return Intrinsics(
        fx=s * intrinsics.fx,
        fy=s * intrinsics.fy,
        cx=s * (intrinsics.cx - box.x0 + 0.5) - 0.5,
        cy=s * (intrinsics.cy - box.y0 + 0.5) - 0.5,
    )


@dataclass
class Preprocessed:
    rgb: np.ndarray | None  # [size, size, 3] uint8
    depth: np.ndarray | None  # [size, size] float32 metres, 0 where invalid
    intrinsics: Intrinsics | None
    box: CropBox


def preprocess(
    rgb: np.ndarray | None = None,
    depth: np.ndarray | None = None,
    intrinsics: Intrinsics | None = None,
    size: int = 224,
    crop: int = 448,
) -> Preprocessed:
    """Crop and resize an RGB image and/or a depth map of the same size; adjust intrinsics.

    ``rgb``: [H, W, 3] uint8. ``depth``: [H, W] float32 metres (invalid already set to 0).
    """
    if rgb is None and depth is None:
        raise ValueError("preprocess needs an RGB image, a depth map, or both")
    shape = (rgb if rgb is not None else depth).shape[:2]
    if rgb is not None and depth is not None and rgb.shape[:2] != depth.shape[:2]:
        raise ValueError(f"RGB size {rgb.shape[1]}x{rgb.shape[0]} differs from depth size "
                         f"{depth.shape[1]}x{depth.shape[0]}")
    box = crop_box(shape[0], shape[1], size=size, crop=crop)
    window = (slice(box.y0, box.y0 + box.side), slice(box.x0, box.x0 + box.side))
    out_rgb = out_depth = None
    if rgb is not None:
        patch = np.ascontiguousarray(rgb[window])
        out_rgb = patch if box.side == size else cv2.resize(patch, (size, size), interpolation=cv2.INTER_AREA)
    if depth is not None:
        patch = np.ascontiguousarray(depth[window], dtype=np.float32)
        # NEAREST_EXACT samples the source pixel whose centre is nearest the output pixel's centre.
        out_depth = (
            patch if box.side == size
            else cv2.resize(patch, (size, size), interpolation=cv2.INTER_NEAREST_EXACT)
        )
    out_k = adjust_intrinsics(intrinsics, box) if intrinsics is not None else None
    return Preprocessed(rgb=out_rgb, depth=out_depth, intrinsics=out_k, box=box)


def normalize_rgb(rgb: np.ndarray) -> np.ndarray:
    """uint8 [..., H, W, 3] → float32 [..., 3, H, W] normalised with ImageNet mean/std."""
    x = (rgb.astype(np.float32) / 255.0 - IMAGENET_MEAN) / IMAGENET_STD
    return np.ascontiguousarray(np.moveaxis(x, -1, -3))
