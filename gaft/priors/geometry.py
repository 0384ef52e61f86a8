"""Camera geometry of the prior: rays, back-projection, planes and paper Eq. 1 (docs/method.md §4).

Camera frame: OpenCV convention, x right, y down, z forward; depth d is the z coordinate, so a
pixel (u, v) back-projects to p = d · ((u - cx)/fx, (v - cy)/fy, 1). A plane is n·p + δ = 0 with a
unit normal n oriented so that the camera origin is on its positive side (δ > 0): the signed height
ê = n·p + δ is then positive above the ground.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gaft.camera import Camera


@dataclass(frozen=True)
class Plane:
    """n·p + offset = 0, unit normal, camera origin on the positive side (offset ≥ 0)."""

    normal: tuple[float, float, float]
    offset: float  # δ: the camera's height above the plane, metres

    def to_dict(self) -> dict:
        return {"normal": [float(v) for v in self.normal], "offset": float(self.offset)}

    def tilt_deg(self) -> float:
        """Angle between the normal and the camera's up axis (-y), degrees: pitch and roll together."""
        return math.degrees(math.acos(max(-1.0, min(1.0, -self.normal[1]))))


def oriented_plane(normal: np.ndarray, offset: float) -> Plane:
    """Normalise (n, δ) and flip it so that the camera origin lies on the positive side."""
    normal = np.asarray(normal, dtype=np.float64)
    norm = float(np.linalg.norm(normal))
    if not norm > 0:
        raise ValueError("plane normal has zero length")
    normal, offset = normal / norm, float(offset) / norm
    if offset < 0:
        normal, offset = -normal, -offset
    return Plane((float(normal[0]), float(normal[1]), float(normal[2])), offset)


def plane_from_pose(camera_height: float, pitch_deg: float, roll_deg: float = 0.0) -> Plane:
    """Ground plane of a camera ``camera_height`` metres above flat ground, pitched down by ``pitch_deg``.

    Unrolled, the world's up direction in camera coordinates is (0, -cos θ, -sin θ). ``roll_deg``
    rotates it about the optical axis, from x towards y (the image appears rotated clockwise for
    a positive roll of the world's up vector).
    """
    theta, phi = math.radians(pitch_deg), math.radians(roll_deg)
    up = np.array([0.0, -math.cos(theta), -math.sin(theta)])
    c, s = math.cos(phi), math.sin(phi)
    up = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ up
    return oriented_plane(up, camera_height)


def rays(camera: Camera, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel rays of a depth map taken by ``camera``: x/z per column [W], y/z per row [H] (read-only, cached)."""
    camera.check(depth.shape, "depth map")
    return camera.rays()


def backproject(depth: np.ndarray, camera: Camera) -> np.ndarray:
    """Points [H, W, 3] float32 in the camera frame (0 where depth is 0)."""
    rx, ry = rays(camera, depth)
    points = np.empty((*depth.shape, 3), dtype=np.float32)
    np.multiply(depth, rx[None, :], out=points[..., 0])
    np.multiply(depth, ry[:, None], out=points[..., 1])
    points[..., 2] = depth
    return points


def signed_height(depth: np.ndarray, camera: Camera, plane: Plane) -> np.ndarray:
    """ê = n·p + δ for every pixel [H, W] float32 (NaN where depth is invalid)."""
    rx, ry = rays(camera, depth)
    n = np.asarray(plane.normal, dtype=np.float32)
    # n·p = d · (n·ray), and n·ray separates into a column term and a row term: no [H, W, 3] cloud needed.
    gain = (n[0] * rx)[None, :] + (n[1] * ry + n[2])[:, None]  # [H, W]
    height = depth * gain
    height += np.float32(plane.offset)
    height[depth <= 0] = np.nan
    return height


def proximity_map(depth: np.ndarray, valid: np.ndarray, height: np.ndarray | None, *, epsilon: float,
                  e_max: float, lam: float, d_max: float, d_min: float | None = None) -> np.ndarray:
    """Paper Eq. 1: M* = W_valid · exp(-λ(d - d_min)) · 1{ε < ê < e_max} · 1{d < d_max}, [H, W] float32.

    ``valid``: [H, W] bool. ``height=None`` drops the height band (the ``depth_only`` prior);
    ``lam=0`` drops the distance decay. ``d_min``, the smallest valid depth of the frame, is computed
    from ``depth[valid]`` unless given.
    """
    mask = valid & (depth < d_max)
    if height is not None:
        with np.errstate(invalid="ignore"):  # NaN heights (invalid pixels) compare False
            mask &= (height > epsilon) & (height < e_max)
    if lam == 0:
        return mask.astype(np.float32)
    if d_min is None:
        values = depth[valid]
        if not values.size:
            return np.zeros(depth.shape, dtype=np.float32)
        d_min = float(values.min())
    arg = depth - np.float32(d_min)
    arg *= np.float32(-lam)
    return np.exp(arg, out=np.zeros(depth.shape, dtype=np.float32), where=mask)


def min_positive_depth(depth: np.ndarray) -> float | None:
    """Smallest positive finite value of a float32 depth map (None when there is none)."""
    depth = np.ascontiguousarray(depth, dtype=np.float32)
    # Positive float32 values order like their bit patterns. Subtracting 1 moves 0 (invalid) to the top
    # of the uint32 range, so one integer min() skips it without a boolean gather; negative, infinite
    # and NaN patterns lie above every positive finite one.
    lowest = (depth.view(np.uint32) - np.uint32(1)).min()
    if lowest == np.uint32(0xFFFFFFFF):  # every pixel is 0
        return None
    value = float(np.array(lowest + np.uint32(1), dtype=np.uint32).view(np.float32))
    return value if value > 0 and np.isfinite(value) else None
