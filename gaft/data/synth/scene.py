"""Scene description of the synthetic forest: ground heightfield, primitive arrays, session lighting, poses.

World frame: x along the path (the robot walks towards +x on the line y = 0), y to the left, z up. The
ground is a tilted plane plus gentle sinusoidal bumps that fade in only beyond a flat corridor around
the path, so the ground under and just ahead of the camera is exactly the recorded plane.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Materials (index into the tables of gaft.data.synth.materials).
BARK, LOG, LOG_LIGHT, STUMP, PROTRUSION, ROCK, LEAF, TWIG = range(1, 9)


@dataclass(frozen=True)
class Ground:
    """z = gx·x + gy·y + m(y)·Σ_k A_k sin(kx_k x + ky_k y + φ_k); m = 0 for |y| ≤ flat, 1 beyond ramp."""

    gx: float
    gy: float
    amp: np.ndarray  # [K] metres
    kx: np.ndarray  # [K] rad/m
    ky: np.ndarray  # [K] rad/m
    phase: np.ndarray  # [K]
    flat: float = 0.9  # half-width (m) of the exactly planar corridor around the path
    ramp: float = 1.6  # the bumps reach full amplitude at |y| = flat + ramp

    def height(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Height and its gradient (z, dz/dx, dz/dy) at world points, all float32 like the inputs."""
        ay = np.abs(y)
        s = np.clip((ay - self.flat) / self.ramp, 0.0, 1.0)
        mask = s * s * (3.0 - 2.0 * s)
        dmask = (6.0 * s * (1.0 - s) / self.ramp) * np.sign(y)
        bump = np.zeros_like(x)
        bx = np.zeros_like(x)
        by = np.zeros_like(x)
        for a, kx, ky, ph in zip(self.amp, self.kx, self.ky, self.phase):
            arg = np.float32(kx) * x + np.float32(ky) * y + np.float32(ph)
            sn, cs = np.sin(arg), np.cos(arg)
            bump += np.float32(a) * sn
            bx += np.float32(a * kx) * cs
            by += np.float32(a * ky) * cs
        z = np.float32(self.gx) * x + np.float32(self.gy) * y + mask * bump
        zx = np.float32(self.gx) + mask * bx
        zy = np.float32(self.gy) + mask * by + dmask * bump
        return z, zx, zy

    def elevation(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Height z alone (what ray marching needs): :meth:`height` without the gradient's cosines."""
        s = np.clip((np.abs(y) - self.flat) / self.ramp, 0.0, 1.0)
        bump = np.zeros_like(x)
        for a, kx, ky, ph in zip(self.amp, self.kx, self.ky, self.phase):
            bump += np.float32(a) * np.sin(np.float32(kx) * x + np.float32(ky) * y + np.float32(ph))
        return np.float32(self.gx) * x + np.float32(self.gy) * y + s * s * (3.0 - 2.0 * s) * bump

    def plane_normal(self) -> np.ndarray:
        """Unit upward normal of the corridor plane z = gx·x + gy·y."""
        n = np.array([-self.gx, -self.gy, 1.0])
        return n / np.linalg.norm(n)


@dataclass
class Cones:
    """Capped truncated cones (cylinders when r0 = r1): trunks, logs, stumps, protrusions, twigs."""

    centre: np.ndarray  # [K, 3] axis midpoint
    axis: np.ndarray  # [K, 3] unit axis
    half: np.ndarray  # [K] half-length along the axis
    r0: np.ndarray  # [K] radius at s = -half
    r1: np.ndarray  # [K] radius at s = +half
    material: np.ndarray  # [K] int
    tint: np.ndarray  # [K, 3] albedo multiplier
    moss: np.ndarray  # [K] moss cover 0..1

    def __len__(self) -> int:
        return len(self.half)


@dataclass
class Ellipsoids:
    """Ellipsoids (spheres when radii are equal), turned by ``yaw`` about the vertical: rocks, foliage."""

    centre: np.ndarray  # [M, 3]
    yaw: np.ndarray  # [M] radians
    radii: np.ndarray  # [M, 3]
    material: np.ndarray  # [M] int
    tint: np.ndarray  # [M, 3]
    moss: np.ndarray  # [M]

    def __len__(self) -> int:
        return len(self.radii)


@dataclass(frozen=True)
class Session:
    """Illumination of one recording session (all colours linear RGB)."""

    sun_dir: np.ndarray  # [3] unit vector towards the sun
    sun_rgb: np.ndarray  # [3]
    ambient_rgb: np.ndarray  # [3]
    sky_rgb: np.ndarray  # [3]
    haze_rgb: np.ndarray  # [3]
    tint: np.ndarray  # [3] white-balance gain of the camera
    exposure: float
    canopy: float  # fraction of sun getting through the canopy on average (dappled light)
    haze_dist: float  # metres


@dataclass
class Scene:
    ground: Ground
    cones: Cones
    ellipsoids: Ellipsoids
    session: Session
    hazards: list[dict] = field(default_factory=list)  # world boxes of hazards: {"corners": [8, 3]}


@dataclass(frozen=True)
class Pose:
    """Camera pose: ``rot`` maps camera (OpenCV: x right, y down, z forward) to world; ``centre`` in world."""

    rot: np.ndarray  # [3, 3]
    centre: np.ndarray  # [3]


def concat_cones(parts: list[Cones]) -> Cones:
    return Cones(*(np.concatenate([getattr(p, f) for p in parts]) for f in Cones.__dataclass_fields__))


def concat_ellipsoids(parts: list[Ellipsoids]) -> Ellipsoids:
    return Ellipsoids(*(np.concatenate([getattr(p, f) for p in parts]) for f in Ellipsoids.__dataclass_fields__))


def camera_pose(ground: Ground, x: float, y: float, height: float, yaw: float, pitch: float,
                roll: float) -> Pose:
    """Pose of a body-mounted camera standing on the corridor plane at (x, y).

    The body's up is the plane normal and its forward the path direction (+x) projected onto the plane,
    turned by ``yaw`` about up; the camera sits ``height`` above the plane along the normal, tilted
    ``pitch`` down and rolled ``roll`` about its optical axis (radians).
    """
    up = ground.plane_normal()
    fwd = np.array([1.0, 0.0, 0.0]) - up[0] * up
    fwd /= np.linalg.norm(fwd)
    left = np.cross(up, fwd)
    cy, sy = np.cos(yaw), np.sin(yaw)
    fwd, left = cy * fwd + sy * left, cy * left - sy * fwd
    cp, sp = np.cos(pitch), np.sin(pitch)
    z_cam = cp * fwd - sp * up
    y_cam = -(cp * up + sp * fwd)  # image down
    x_cam = np.cross(y_cam, z_cam)  # image right
    cr, sr = np.cos(roll), np.sin(roll)
    x_r = cr * x_cam - sr * y_cam
    y_r = sr * x_cam + cr * y_cam
    rot = np.stack([x_r, y_r, z_cam], axis=1)
    base = np.array([x, y, ground.gx * x + ground.gy * y])
    return Pose(rot=rot, centre=base + height * up)


def plane_in_camera(ground: Ground, pose: Pose) -> tuple[np.ndarray, float]:
    """Corridor plane in camera coordinates: (n [3], offset) with n·p + offset = height above it."""
    up = ground.plane_normal()
    n = pose.rot.T @ up
    offset = float(up @ pose.centre)  # the plane passes through the origin of the world
    return n, offset


def pitch_roll_from_normal(n: np.ndarray) -> tuple[float, float]:
    """(pitch, roll) in degrees from the camera-frame plane normal n = (sin r·cos p, −cos r·cos p, −sin p).

    The inverse of :func:`gaft.priors.geometry.plane_from_pose`, which gives the plane of a recorded
    (height, pitch, roll).
    """
    pitch = float(np.degrees(np.arcsin(-np.clip(n[2], -1.0, 1.0))))
    roll = float(np.degrees(np.arctan2(n[0], -n[1])))
    return pitch, roll
