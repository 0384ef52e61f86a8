"""The one preprocessing function of both stages (docs/method.md §3).

Bottom-centre square crop of side c = min(crop, H, W) at x0 = (W - c) / 2, y0 = H - c, resized to
``size``: RGB with area interpolation, depth with nearest neighbour so that invalid zeros are never
averaged into valid depth. The camera follows the crop and resize (:meth:`gaft.camera.Camera.crop_resize`):
``camera`` is the one of the depth map's pixels (the source pixels the nearest-neighbour resize copied,
what back-projection needs), ``rgb_camera`` the pixel-centre one of the area-resized RGB image; they differ
by a quarter output pixel at 448 → 224 (docs/method.md §14 D3.3).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from gaft.camera import Camera, CropBox, crop_box

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)


@dataclass
class Preprocessed:
    rgb: np.ndarray | None  # [size, size, 3] uint8
    depth: np.ndarray | None  # [size, size] float32 metres, 0 where invalid
    camera: Camera | None  # of the [size, size] depth map: the source pixels nearest neighbour copied
    box: CropBox
    rgb_camera: Camera | None = None  # of the [size, size] RGB image (area resize, pixel-centre convention)


def preprocess(
    rgb: np.ndarray | None = None,
    depth: np.ndarray | None = None,
    camera: Camera | None = None,
    size: int = 224,
    crop: int = 448,
) -> Preprocessed:
    """Crop and resize an RGB image and/or a depth map of the same size; adjust the camera.

    ``rgb``: [H, W, 3] uint8. ``depth``: [H, W] float32 metres (invalid already set to 0). ``camera``:
    of the [H, W] images, or None.
    """
    if rgb is None and depth is None:
        raise ValueError("preprocess needs an RGB image, a depth map, or both")
    shape = (rgb if rgb is not None else depth).shape[:2]
    if rgb is not None and depth is not None and rgb.shape[:2] != depth.shape[:2]:
        raise ValueError(f"RGB size {rgb.shape[1]}x{rgb.shape[0]} differs from depth size "
                         f"{depth.shape[1]}x{depth.shape[0]}")
    if camera is not None:
        camera.check(shape, "the image to preprocess")
    box = crop_box(shape[0], shape[1], size=size, crop=crop)
    window = (slice(box.y0, box.y0 + box.side), slice(box.x0, box.x0 + box.side))
    out_rgb = out_depth = None
    if rgb is not None:
        patch = np.ascontiguousarray(rgb[window])
        out_rgb = patch if box.side == size else cv2.resize(patch, (size, size), interpolation=cv2.INTER_AREA)
    if depth is not None:
        # the source pixel whose centre is nearest each output pixel's centre; the depth camera is built
        # from the same indices, so every value keeps the ray it was measured on
        sources = box.nearest_sources()
        out_depth = np.ascontiguousarray(depth[np.ix_(box.y0 + sources, box.x0 + sources)], dtype=np.float32)
    out_camera = camera.crop_resize(box, "nearest") if camera is not None else None
    rgb_camera = camera.crop_resize(box, "area") if camera is not None else None
    return Preprocessed(rgb=out_rgb, depth=out_depth, camera=out_camera, box=box, rgb_camera=rgb_camera)


def normalize_rgb(rgb: np.ndarray) -> np.ndarray:
    """uint8 [..., H, W, 3] → float32 [..., 3, H, W] normalised with ImageNet mean/std."""
    x = (rgb.astype(np.float32) / 255.0 - IMAGENET_MEAN) / IMAGENET_STD
    return np.ascontiguousarray(np.moveaxis(x, -1, -3))
