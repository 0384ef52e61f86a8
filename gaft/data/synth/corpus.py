"""The two synthetic corpora: sequence plans, per-sequence rendering, sensor model, manifest rows.

Traversal (Stage 1, docs/method.md §2.1): a legged robot's RGB-D camera walking short straight paths.
Hazard (Stage 2, docs/method.md §2.2): a lower rover camera, RGB only; approach runs ending close to a light
fallen log or a dark woody protrusion, and normal traversal with distractors.

Every sequence is a pure function of (seed, corpus, kind, index): its layout, session, poses and sensor
noise are drawn from generators seeded by that tuple, so sequences render independently in any worker
and in any order.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from gaft.camera import Camera
from gaft.data.synth import layout
from gaft.data.synth.primitives import corners, scene_boxes
from gaft.data.synth.raycast import project_boxes
from gaft.data.synth.render import render, render_tables
from gaft.data.synth.scene import Scene, camera_pose, concat_cones, pitch_roll_from_normal, plane_in_camera
from gaft.data.synth.sunlight import path_shadows
from gaft.data.synth.textures import textures
from gaft.io import atomic_write

TRAVERSAL_CAMERA = Camera(fx=386.5, fy=386.5, cx=321.2, cy=238.9, width=640, height=480)
# The rover's camera: lower, narrower (63° horizontal field of view) and 480×360, a different sensor
# from the legged robot's; the shared preprocessing crops its bottom-centre 360 px square.
HAZARD_CAMERA = Camera(fx=390.0, fy=390.0, cx=238.2, cy=182.3, width=480, height=360)
DEPTH_SCALE = 0.001  # metres per stored unit (RealSense convention)
DEPTH_RANGE = 7.0  # metres: farther returns are invalid (0)
NOISE_SEED = 20240612  # the depth sensor's noise table (part of the sensor model, like the textures)

# The paper's hazard set: (approach runs, positive frames) per scenario, and normal frames.
PAPER_POSITIVES = {"log": (29, 67), "protrusion": (11, 57)}
PAPER_NORMALS = 2817
NORMALS_PER_SEQUENCE = 40
TRAVERSAL_PER_SEQUENCE = 20

# "pretrain": the label-free corpus a stand-in backbone is pretrained on (``gaft synth --preset pretrain``):
# traversal-style RGB-D, its own scenes (its own code in every generator seed), never a benchmark frame
_CORPUS_CODE = {"traversal": 1, "hazard": 2, "pretrain": 3}
_KIND_CODE = {"traversal": 0, "normal": 1, "log": 2, "protrusion": 3}
# Fast zlib level and the SUB filter: a third quicker than adaptive filtering at the same size.
_PNG = [cv2.IMWRITE_PNG_COMPRESSION, 1] + ([cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB]
                                           if hasattr(cv2, "IMWRITE_PNG_FILTER_SUB") else [])


@dataclass(frozen=True)
class SequenceSpec:
    """One recording: ``kind`` is traversal | normal | log | protrusion; ``index`` counts within its kind."""

    corpus: str
    kind: str
    index: int
    n_frames: int

    @property
    def name(self) -> str:
        if self.corpus == "pretrain":
            return f"pre{self.index:03d}"
        if self.kind == "traversal":
            return f"seq{self.index:03d}"
        if self.kind == "normal":
            return f"normal_t{self.index:03d}"
        return f"{self.kind}_r{self.index:02d}"

    def frame_stem(self, frame: int) -> str:
        if self.kind == "traversal":
            return f"{self.name}_{frame:05d}"
        if self.kind == "normal":
            return f"{self.name}_f{frame:04d}"
        return f"{self.name}_f{frame:02d}"

    def rng(self, seed: int, *extra: int) -> np.random.Generator:
        return np.random.default_rng([seed, _CORPUS_CODE[self.corpus], _KIND_CODE[self.kind], self.index, *extra])


def _split(total: int, parts: int) -> list[int]:
    base, extra = divmod(total, parts)
    return [base + (1 if i < extra else 0) for i in range(parts)]


def hazard_counts(scale: float) -> dict:
    """Runs and frames per scenario and normal frames at ``scale`` × the paper's counts.

    At least 2 runs and 2 frames per scenario and 10 normal frames; runs never exceed frames.
    """
    if not scale > 0:
        raise ValueError(f"scale must be > 0, got {scale}")
    counts = {}
    for name, (runs, frames) in PAPER_POSITIVES.items():
        f = max(2, int(round(frames * scale)))
        counts[name] = {"runs": min(f, max(2, int(round(runs * scale)))), "frames": f}
    normals = max(10, int(round(PAPER_NORMALS * scale)))
    counts["normal"] = {"frames": normals, "sequences": max(1, int(round(normals / NORMALS_PER_SEQUENCE)))}
    return counts


def traversal_plan(n_frames: int, min_sequences: int = 3) -> list[SequenceSpec]:
    """Traversal frames split into sequences of about 20 frames (at least ``min_sequences``)."""
    if n_frames < min_sequences:
        raise ValueError(f"traversal needs at least {min_sequences} frames, got {n_frames}")
    n_seq = max(min_sequences, int(round(n_frames / TRAVERSAL_PER_SEQUENCE)))
    return [SequenceSpec("traversal", "traversal", i, n) for i, n in enumerate(_split(n_frames, n_seq))]


def pretrain_plan(n_frames: int) -> list[SequenceSpec]:
    """The pretraining corpus: traversal-style sequences of about 20 frames, drawn apart from the benchmark."""
    return [SequenceSpec("pretrain", "traversal", s.index, s.n_frames) for s in traversal_plan(n_frames)]


def hazard_plan(scale: float, seed: int) -> list[SequenceSpec]:
    """Positive approach runs (frames per run drawn around the paper's mean) and normal traversals."""
    counts = hazard_counts(scale)
    plan = []
    for name in PAPER_POSITIVES:
        runs, frames = counts[name]["runs"], counts[name]["frames"]
        rng = np.random.default_rng([seed, _CORPUS_CODE["hazard"], _KIND_CODE[name], 10**6])
        # One frame per run, the rest spread unevenly: real pre-intervention windows vary in length.
        per_run = 1 + rng.multinomial(frames - runs, rng.dirichlet(np.full(runs, 2.0)))
        plan += [SequenceSpec("hazard", name, i, int(n)) for i, n in enumerate(per_run)]
    normal = counts["normal"]
    plan += [SequenceSpec("hazard", "normal", i, n) for i, n in enumerate(_split(normal["frames"],
                                                                                 normal["sequences"]))]
    return plan


# ---------------------------------------------------------------------------------------------- sensors


@lru_cache(maxsize=1)
def _depth_noise() -> np.ndarray:
    """Standard normal draws [2048, 2048] float32 (fixed seed); frames read windows at random offsets."""
    return np.random.default_rng(NOISE_SEED).standard_normal((2048, 2048), dtype=np.float32)


def sense_depth(z: np.ndarray, kind: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Ideal z-depth [H, W] (inf = sky) → 16-bit millimetres with a stereo sensor's faults (0 = invalid).

    Noise σ = 1 mm + 2.5 mm·z² (stereo error grows with the square of range), blob-shaped dropout,
    invalid pixels at depth discontinuities (occlusion shadows) and beyond ``DEPTH_RANGE``. The per-pixel
    normal draws (noise, and isolated speckle dropouts where a second draw is beyond ±2.88σ, 0.4% of
    pixels) are windows of one fixed table at offsets drawn from ``rng``: the frame's randomness costs
    a few integers instead of two full-frame draws.
    """
    H, W = z.shape
    table = _depth_noise()
    (ny, sy), (nx, sx) = rng.integers(0, table.shape[0] - H, 2), rng.integers(0, table.shape[1] - W, 2)
    noise, speckle = table[ny:ny + H, nx:nx + W], table[sy:sy + H, sx:sx + W]
    valid = z < DEPTH_RANGE + 0.5  # false for inf (sky)
    zz = np.where(valid, z, np.float32(0)).astype(np.float32)
    noisy = zz * zz
    noisy *= np.float32(0.0025)
    noisy += np.float32(0.001)
    noisy *= noise
    noisy += zz
    valid &= (noisy < DEPTH_RANGE) & (noisy > 0.1)  # the sensor's range applies to what it measures
    valid &= np.abs(speckle) < np.float32(2.878)
    # Dropout blobs on a quarter-resolution grid (they are tens of pixels wide), nearest-upsampled.
    ox, oy = rng.uniform(0, 512, 2)
    scale = rng.uniform(2.4, 5.6)
    v, u = np.mgrid[0:H // 4, 0:W // 4].astype(np.float32)
    blob = textures().holes.sample(u * scale + ox, v * scale + oy) < rng.uniform(0.86, 0.93)
    valid &= cv2.resize(blob.reshape(H // 4, W // 4).view(np.uint8), (W, H), interpolation=cv2.INTER_NEAREST) > 0
    # Stereo matching fails at occlusion boundaries: drop a pixel wherever depth jumps next to it.
    floor = np.maximum(zz, np.float32(0.3)) * np.float32(0.08)
    jump = np.abs(zz[:, 1:] - zz[:, :-1]) > floor[:, 1:]
    valid[:, 1:] &= ~jump
    valid[:, :-1] &= ~jump
    jump = np.abs(zz[1:] - zz[:-1]) > floor[1:]
    valid[1:] &= ~jump
    valid[:-1] &= ~jump
    mm = noisy * np.float32(1 / DEPTH_SCALE)
    mm += np.float32(0.5)  # round half up; the range check above keeps mm in [100, 7000]
    mm *= valid
    return mm.astype(np.uint16)


def build_tables() -> None:
    """Build every process-wide lookup table (textures, grain, tone curve, depth noise; about 0.5 s).

    Called before a pool forks, so the workers share the tables instead of each building them.
    """
    textures()
    render_tables()
    _depth_noise()


def write_png(path: Path, image: np.ndarray) -> None:
    """Write a PNG atomically (temp file in the same folder, then ``os.replace``)."""
    ok, buf = cv2.imencode(".png", image, _PNG)
    if not ok:
        raise OSError(f"could not encode {path}")
    atomic_write(path, buf.tobytes())


# ------------------------------------------------------------------------------------------- sequences


def _traversal_scene(spec: SequenceSpec, rng: np.random.Generator):
    ground = layout.make_ground(rng)
    session, density = layout.make_session(rng, "traversal")
    step = rng.uniform(0.2, 0.45)
    path_end = step * (spec.n_frames - 1)
    # The lowest image rows look at most ~0.8 m ahead: the corridor stays clear that far past the end.
    clear = path_end + 0.9
    scene = layout.forest(rng, ground, session, density, path_end, clear, clutter=rng.uniform(0.7, 1.5),
                          logs_across=int(rng.integers(1, 3)), across_from=clear)
    height = rng.uniform(0.3, 0.5)
    pitch0 = rng.uniform(11.5, 23.5)
    n = spec.n_frames
    i = np.arange(n)
    phase = rng.uniform(0, 2 * np.pi, 4)
    poses = dict(
        x=i * step,
        y=np.clip(0.06 * np.sin(0.5 * i + phase[0]) + rng.normal(0, 0.02, n), -0.15, 0.15),
        height=np.clip(height + 0.012 * np.sin(2.1 * i + phase[1]) + rng.normal(0, 0.004, n), 0.3, 0.5),
        yaw=np.radians(np.clip(7 * np.sin(0.3 * i + phase[2]) + rng.normal(0, 2, n), -12, 12)),
        pitch=np.radians(np.clip(pitch0 + 1.2 * np.sin(0.7 * i + phase[3]) + rng.normal(0, 0.6, n), 10, 25)),
        roll=np.radians(np.clip(rng.normal(0, 1.8, n), -5, 5)),
    )
    return scene, poses


def _pretrain_scene(spec: SequenceSpec, rng: np.random.Generator):
    """A traversal walk past the kinds of objects a robot meets, so depth teaches what stands out of the ground.

    Light logs and dark stumps lie beside the path (and logs across it beyond the clear stretch) in the
    traversal's neutral light: the geometry of both hazard morphologies, never their scenario styles.
    """
    scene, poses = _traversal_scene(spec, rng)
    path_end = float(poses["x"].max())
    extra = layout.forest(rng, scene.ground, scene.session, 0.0, path_end, path_end + 0.9, clutter=0.5,
                          light_logs_off_path=int(rng.poisson(2.0)), dark_stumps_off_path=int(rng.poisson(2.5)))
    scene = Scene(ground=scene.ground, cones=concat_cones([scene.cones, extra.cones]), ellipsoids=scene.ellipsoids,
                  session=scene.session)
    return scene, poses


def _hazard_scene(spec: SequenceSpec, rng: np.random.Generator):
    ground = layout.make_ground(rng, max_slope_deg=5.0)
    session, density = layout.make_session(rng, spec.kind)
    n = spec.n_frames
    i = np.arange(n)
    hazard = None
    if spec.kind == "normal":
        step = rng.uniform(0.35, 0.6)
        path_end = step * (n - 1)
        clear = path_end + 5.0  # nothing on the path within 5 m of any frame
        scene = layout.forest(rng, ground, session, density, path_end, clear, clutter=rng.uniform(0.8, 1.6),
                              light_logs_off_path=int(rng.poisson(1.5)), dark_stumps_off_path=int(rng.poisson(2.0)),
                              logs_across=int(rng.random() < 0.5), across_from=clear, twigs_on_path=True)
        x = i * step
    else:
        x_h = 6.0
        scene = layout.forest(rng, ground, session, density, x_h, x_h - 0.3, clutter=rng.uniform(0.8, 1.6),
                              light_logs_off_path=int(rng.poisson(0.5)), dark_stumps_off_path=int(rng.poisson(0.7)),
                              twigs_on_path=True)
        if spec.kind == "log":
            hazard = layout.hazard_log(rng, ground, x_h)
            reach = float(hazard.r0.max())
        else:
            hazard = layout.protrusion_cones(rng, ground, x_h, rng.uniform(-0.25, 0.25))
            reach = 0.05
        scene = Scene(ground=scene.ground, cones=concat_cones([scene.cones, hazard]), ellipsoids=scene.ellipsoids,
                      session=scene.session)
        # The pre-intervention window ends within about a metre of the hazard.
        d_end = rng.uniform(0.4, 0.95)
        spacing = rng.uniform(0.12, 0.32)
        x = x_h - reach - (d_end + spacing * (n - 1 - i))
    pitch0 = rng.uniform(6.0, 11.0)
    poses = dict(
        x=x,
        y=np.clip(rng.normal(0, 0.05, n), -0.2, 0.2),
        height=np.clip(0.25 + rng.normal(0, 0.006, n), 0.23, 0.27),
        yaw=np.radians(np.clip(rng.normal(0, 5, n), -10, 10)),
        pitch=np.radians(pitch0 + rng.normal(0, 0.8, n)),
        roll=np.radians(np.clip(rng.normal(0, 1.5, n), -4, 4)),
    )
    return scene, poses, hazard


def _pose(scene, poses, j):
    return camera_pose(scene.ground, poses["x"][j], poses["y"][j], poses["height"][j], poses["yaw"][j],
                       poses["pitch"][j], poses["roll"][j])


def render_sequence(out_dir: str | Path, spec: SequenceSpec, seed: int, resume: bool = True,
                    only: set[int] | None = None) -> dict:
    """Render (or, when resuming, skip existing) frames of one sequence; return its manifest rows.

    ``only``: render just these frame indices (rows are still returned for every frame).
    """
    out = Path(out_dir)
    rng = spec.rng(seed)
    rows: dict[str, list] = {"manifest": [], "ground_truth": [], "boxes": []}
    if spec.corpus in ("traversal", "pretrain"):
        scene, poses = (_traversal_scene if spec.corpus == "traversal" else _pretrain_scene)(spec, rng)
        path_shadows(scene, float(poses["x"].min()), float(poses["x"].max()))
        for j in range(spec.n_frames):
            stem = spec.frame_stem(j)
            rgb_rel, depth_rel = f"rgb/{stem}.png", f"depth/{stem}.png"
            pose = _pose(scene, poses, j)
            done = resume and (out / "traversal" / rgb_rel).exists() and (out / "traversal" / depth_rel).exists()
            if not done and (only is None or j in only):
                frame_rng = spec.rng(seed, j, 1)
                bgr, z, kind = render(scene, TRAVERSAL_CAMERA, pose, frame_rng, bgr=True)
                write_png(out / "traversal" / depth_rel, sense_depth(z, kind, frame_rng))
                write_png(out / "traversal" / rgb_rel, bgr)
            n, offset = plane_in_camera(scene.ground, pose)
            pitch, roll = pitch_roll_from_normal(n)
            rows["manifest"].append((rgb_rel, depth_rel, spec.name))
            rows["ground_truth"].append((rgb_rel, spec.name, f"{offset:.5f}", f"{pitch:.4f}", f"{roll:.4f}",
                                         *(f"{v:.7f}" for v in n), f"{offset:.5f}"))
        return rows
    scene, poses, hazard = _hazard_scene(spec, rng)
    path_shadows(scene, float(poses["x"].min()), float(poses["x"].max()))
    label = 0 if spec.kind == "normal" else 1
    scenario = "" if spec.kind == "normal" else spec.kind
    hazard_corners = None
    if hazard is not None:
        box_corners, _ = scene_boxes(Scene(ground=scene.ground, cones=hazard, ellipsoids=scene.ellipsoids,
                                           session=scene.session))
        hazard_corners = box_corners.reshape(1, -1, 3)
    for j in range(spec.n_frames):
        stem = spec.frame_stem(j)
        rel = f"images/{stem}.png"
        pose = _pose(scene, poses, j)
        if not (resume and (out / "hazard" / rel).exists()) and (only is None or j in only):
            bgr, _, _ = render(scene, HAZARD_CAMERA, pose, spec.rng(seed, j, 1), bgr=True)
            write_png(out / "hazard" / rel, bgr)
        rows["manifest"].append((rel, str(label), scenario, spec.name, stem))
        if hazard_corners is not None:
            box = _hull_rect(hazard_corners, pose)
            if box is not None:
                rows["boxes"].append((stem, *box))
    return rows


def _hull_rect(box_corners: np.ndarray, pose) -> tuple[int, int, int, int] | None:
    """Image rectangle of the union of boxes (all corners taken as one convex hull)."""
    rect = project_boxes(box_corners.astype(np.float32), HAZARD_CAMERA, pose)[0]
    return None if rect[0] < 0 else tuple(int(v) for v in rect)


__all__ = ["HAZARD_CAMERA", "TRAVERSAL_CAMERA", "SequenceSpec", "build_tables", "corners", "hazard_counts",
           "hazard_plan", "pretrain_plan", "render_sequence", "sense_depth", "traversal_plan"]
