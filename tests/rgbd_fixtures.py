"""Analytic RGB-D fixtures: flat ground seen from a known camera height and pitch, with boxes on it.

World frame: X right, Y forward, Z up, ground Z = 0, camera at (0, 0, camera_height) pitched down by
``pitch_deg`` and rolled by ``roll_deg`` about its optical axis (the convention of
``gaft.priors.geometry.plane_from_pose``). Rendering is exact ray casting, so depth, world height and
which surface a pixel sees are known in closed form.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from gaft.camera import Camera


@dataclass
class Box:
    x0: float
    x1: float
    y0: float
    y1: float
    height: float


@dataclass
class Scene:
    camera_height: float = 0.4
    pitch_deg: float = 25.0
    roll_deg: float = 0.0
    boxes: list[Box] = field(default_factory=lambda: [Box(-0.25, 0.25, 1.3, 1.7, 0.2)])
    max_range: float = 20.0  # rays that hit nothing nearer are invalid (sky)


@dataclass
class Render:
    depth: np.ndarray  # [H, W] float64 metres (z), 0 where no hit
    height: np.ndarray  # [H, W] float64 world Z of the hit (NaN where no hit)
    surface: np.ndarray  # [H, W] int: -1 none, 0 ground, 1 + i box i
    edge: np.ndarray  # [H, W] bool: a pixel whose 3x3 neighbourhood sees another surface

    def rgb(self) -> np.ndarray:
        """[H, W, 3] uint8 colour by surface (ground brown, boxes green, nothing sky blue)."""
        palette = np.array([[150, 200, 255], [120, 90, 60], [40, 160, 60], [200, 60, 60], [60, 60, 200]], np.uint8)
        return palette[np.clip(self.surface + 1, 0, len(palette) - 1)]


def camera_to_world(scene: Scene) -> np.ndarray:
    """Rotation [3, 3] whose columns are the camera axes (x, y, z) in world coordinates."""
    t, r = math.radians(scene.pitch_deg), math.radians(scene.roll_deg)
    pitched = np.array([[1.0, 0.0, 0.0], [0.0, -math.sin(t), math.cos(t)], [0.0, -math.cos(t), -math.sin(t)]])
    c, s = math.cos(-r), math.sin(-r)
    return pitched @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def render(scene: Scene, intrinsics: Camera, height: int, width: int) -> Render:
    k = intrinsics
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    ray = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(u)], axis=-1)  # z = 1: t is depth
    direction = ray @ camera_to_world(scene).T  # [H, W, 3] world
    origin = np.array([0.0, 0.0, scene.camera_height])
    best = np.full((height, width), np.inf)
    surface = np.full((height, width), -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ground = np.where(direction[..., 2] < 0, -scene.camera_height / direction[..., 2], np.inf)
        hit = t_ground < best
        best[hit], surface[hit] = t_ground[hit], 0
        for i, b in enumerate(scene.boxes):
            lo = np.array([b.x0, b.y0, 0.0]) - origin
            hi = np.array([b.x1, b.y1, b.height]) - origin
            t1, t2 = lo / direction, hi / direction  # [H, W, 3] slab crossings
            t_near = np.nanmax(np.minimum(t1, t2), axis=-1)
            t_far = np.nanmin(np.maximum(t1, t2), axis=-1)
            hit = (t_near <= t_far) & (t_near > 0) & (t_near < best)
            best[hit], surface[hit] = t_near[hit], 1 + i
    miss = ~np.isfinite(best) | (best > scene.max_range)
    surface[miss] = -1
    depth = np.where(miss, 0.0, best)
    world_z = np.where(miss, np.nan, scene.camera_height + depth * direction[..., 2])
    padded = np.pad(surface, 1, mode="edge")
    windows = np.lib.stride_tricks.sliding_window_view(padded, (3, 3))
    edge = (windows != surface[..., None, None]).any(axis=(-1, -2))
    return Render(depth, world_z, surface, edge)


def write_set(root: Path, frames: list[np.ndarray | tuple[np.ndarray, np.ndarray]], intrinsics: Camera,
              depth_format: str = "png", depth_scale: float = 0.0001, depth_max: float | None = None,
              sequences: list[str] | None = None, names: list[str] | None = None) -> Path:
    """Write a traversal set: rgb/NAME.png, depth/NAME.(png|npy), camera.json, manifest.csv.

    ``frames``: depth maps [H, W] (metres, 0 invalid) or (rgb, depth) pairs.
    """
    root = Path(root)
    (root / "rgb").mkdir(parents=True, exist_ok=True)
    (root / "depth").mkdir(exist_ok=True)
    rows = []
    for i, frame in enumerate(frames):
        rgb, depth = frame if isinstance(frame, tuple) else (None, frame)
        if rgb is None:
            rgb = np.full((*depth.shape, 3), 128, np.uint8)
        name = names[i] if names else f"frame_{i:04d}"
        cv2.imwrite(str(root / "rgb" / f"{name}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        if depth_format == "png":
            stored = np.round(np.nan_to_num(depth, nan=0.0, posinf=0.0, neginf=0.0) / depth_scale)
            stored[(stored < 0) | (stored > 65535)] = 0  # out of the 16-bit range: stored as invalid
            cv2.imwrite(str(root / "depth" / f"{name}.png"), stored.astype(np.uint16))
            depth_name = f"depth/{name}.png"
        else:
            np.save(root / "depth" / f"{name}.npy", depth.astype(np.float32))
            depth_name = f"depth/{name}.npy"
        rows.append([f"rgb/{name}.png", depth_name] + ([sequences[i]] if sequences else []))
    h, w = (frames[0][1] if isinstance(frames[0], tuple) else frames[0]).shape
    camera = {"fx": intrinsics.fx, "fy": intrinsics.fy, "cx": intrinsics.cx, "cy": intrinsics.cy,
              "width": w, "height": h, "depth_scale": depth_scale, "depth_max": depth_max}
    (root / "camera.json").write_text(json.dumps(camera))
    with open(root / "manifest.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["rgb", "depth"] + (["sequence"] if sequences else []))
        writer.writerows(rows)
    return root


VGA = Camera(fx=525.0, fy=525.0, cx=319.5, cy=239.5, width=640, height=480)
NATIVE = Camera(fx=200.0, fy=200.0, cx=111.5, cy=111.5, width=224, height=224)  # preprocessing is the identity
