"""``sensor_msgs/CameraInfo`` → the camera of a bag: intrinsics, size, distortion, and undistortion maps.

gaft's prior assumes undistorted pinhole images (``camera.json`` holds K, width, height). A camera whose
distortion coefficients are not all zero is refused unless the images are undistorted here (OpenCV:
``plumb_bob`` and ``rational_polynomial`` through ``initUndistortRectifyMap``, ``equidistant`` through the
fisheye model; the new K keeps only valid pixels) or the distortion is knowingly ignored.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
PINHOLE_MODELS = ("plumb_bob", "rational_polynomial")
FISHEYE_MODELS = ("equidistant",)


@dataclass(frozen=True)
class CameraModel:
    """The camera a ``CameraInfo`` message describes (K row-major, as ROS orders it)."""

    width: int
    height: int
    K: tuple[float, ...]  # 9 values, row-major 3x3
    D: tuple[float, ...]  # distortion coefficients, in the order of distortion_model
    distortion_model: str
    frame_id: str = ""

    @property
    def matrix(self) -> np.ndarray:
        return np.asarray(self.K, dtype=np.float64).reshape(3, 3)

    @property
    def distorted(self) -> bool:
        return any(d != 0.0 for d in self.D)

    def describe(self) -> str:
        k = self.matrix
        text = (f"{self.width}x{self.height}, fx={k[0, 0]:g} fy={k[1, 1]:g} cx={k[0, 2]:g} cy={k[1, 2]:g}")
        if self.distorted:
            text += f", {self.distortion_model or 'unnamed'} D=[{', '.join(f'{d:g}' for d in self.D)}]"
        return text

    def differences(self, other: CameraModel, rtol: float = 1e-6) -> list[str]:
        """What differs from ``other`` (size, K, distortion), in words; empty when they are the same camera."""
        found = []
        if (self.width, self.height) != (other.width, other.height):
            found.append(f"size {self.width}x{self.height} → {other.width}x{other.height}")
        if not np.allclose(self.K, other.K, rtol=rtol, atol=1e-9):
            found.append(f"K {list(self.K)} → {list(other.K)}")
        if self.distortion_model != other.distortion_model or len(self.D) != len(other.D) or not np.allclose(
                self.D, other.D, rtol=rtol, atol=1e-12):
            found.append(f"distortion {self.distortion_model} {list(self.D)} → {other.distortion_model} "
                         f"{list(other.D)}")
        return found

    def problem(self) -> str | None:
        """Why these intrinsics cannot be used (uncalibrated, skew, non-positive focal length), or None."""
        k = self.matrix
        if not np.isfinite(k).all() or not np.any(k):
            return "K is all zero or not finite: the camera is not calibrated"
        if not (k[0, 0] > 0 and k[1, 1] > 0):
            return f"K has fx = {k[0, 0]:g}, fy = {k[1, 1]:g}; both must be > 0"
        if k[0, 1] != 0.0:
            return f"K has a skew term K[0][1] = {k[0, 1]:g}; gaft supports skew-free pinholes only"
        if self.width <= 0 or self.height <= 0:
            return f"width x height is {self.width}x{self.height}"
        return None

    def as_json(self, depth_scale: float = 0.001, depth_max: float | None = None) -> dict:
        """The ``camera.json`` of the Stage 1 layout (``K`` row-major, as the README describes)."""
        return {"K": [float(v) for v in self.K], "width": int(self.width), "height": int(self.height),
                "depth_scale": depth_scale, "depth_max": depth_max}


def camera_model(msg: object) -> CameraModel:
    """The camera of a deserialised ``CameraInfo`` (ROS 1 names its fields ``K``/``D``, ROS 2 ``k``/``d``)."""
    k = getattr(msg, "k", None)
    if k is None:
        k = msg.K
    d = getattr(msg, "d", None)
    if d is None:
        d = msg.D
    header = getattr(msg, "header", None)
    return CameraModel(int(msg.width), int(msg.height), tuple(float(v) for v in np.asarray(k).ravel()),
                       tuple(float(v) for v in np.asarray(d).ravel()), str(msg.distortion_model),
                       str(getattr(header, "frame_id", "")))


def undistorted(camera: CameraModel) -> CameraModel:
    """The camera of the undistorted images: new K (valid pixels only, same size), no distortion.

    Raises ValueError for a distortion model OpenCV cannot undo.
    """
    size = (camera.width, camera.height)
    K, D = camera.matrix, np.asarray(camera.D, dtype=np.float64)
    if camera.distortion_model in FISHEYE_MODELS:
        new = cv2.fisheye.estimateNewCameraMatrixForUndistortRectify(K, D[:4].reshape(4, 1), size, np.eye(3),
                                                                     balance=0.0)
    elif camera.distortion_model in PINHOLE_MODELS or not camera.distortion_model:
        new, _ = cv2.getOptimalNewCameraMatrix(K, D, size, 0.0, size)
    else:
        raise ValueError(f"distortion model {camera.distortion_model!r} cannot be undistorted here (supported: "
                         f"{', '.join(PINHOLE_MODELS + FISHEYE_MODELS)})")
    new = np.asarray(new, dtype=np.float64)
    new[0, 1] = 0.0
    return replace(camera, K=tuple(float(v) for v in new.ravel()), D=(), distortion_model="")


def undistort_maps(camera: CameraModel) -> tuple[np.ndarray, np.ndarray]:
    """``cv2.remap`` maps [H, W] from the undistorted image (:func:`undistorted`) into the recorded one."""
    size = (camera.width, camera.height)
    K, D = camera.matrix, np.asarray(camera.D, dtype=np.float64)
    new = undistorted(camera).matrix
    if camera.distortion_model in FISHEYE_MODELS:
        return cv2.fisheye.initUndistortRectifyMap(K, D[:4].reshape(4, 1), np.eye(3), new, size, cv2.CV_32FC1)
    return cv2.initUndistortRectifyMap(K, D, None, new, size, cv2.CV_32FC1)
