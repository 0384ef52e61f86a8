"""Random forest layouts: ground, session lighting, trunks, logs, stumps, rocks, bushes, hazards.

Each builder draws from the generator it is given, so a layout is a pure function of its seed. Objects
that would stand in the flat corridor around the path are only allowed ahead of ``clear_until`` (the
farthest point the camera's lowest rows look at), which keeps the ground near the camera planar and
unoccluded.
"""

from __future__ import annotations

import numpy as np

from gaft.data.synth.scene import (
    BARK,
    LEAF,
    LOG,
    LOG_LIGHT,
    PROTRUSION,
    ROCK,
    STUMP,
    TWIG,
    Cones,
    Ellipsoids,
    Ground,
    Scene,
    Session,
    concat_cones,
    concat_ellipsoids,
)

F32 = np.float32

# Recording-session styles. Hazard scenarios were recorded in their own sessions, so their light,
# white balance and forest density differ from the normal traversal: a shortcut a probe can learn.
STYLES = {
    "traversal": dict(tint=(1.0, 1.0, 1.0), tint_sd=0.04, exposure=(0.85, 1.25), canopy=(0.3, 0.65),
                      density=(0.05, 0.10), elevation=(25, 65)),
    "normal": dict(tint=(1.0, 1.0, 1.0), tint_sd=0.035, exposure=(0.85, 1.2), canopy=(0.3, 0.6),
                   density=(0.05, 0.10), elevation=(25, 60)),
    "log": dict(tint=(1.10, 1.0, 0.86), tint_sd=0.025, exposure=(1.15, 1.4), canopy=(0.55, 0.75),
                density=(0.03, 0.055), elevation=(40, 65)),
    "protrusion": dict(tint=(0.90, 1.04, 1.03), tint_sd=0.025, exposure=(0.65, 0.85), canopy=(0.15, 0.35),
                       density=(0.11, 0.16), elevation=(20, 35)),
}


def make_session(rng: np.random.Generator, style: str) -> tuple[Session, float]:
    """Session lighting and the trunk density (per m²) of a recording in the given style."""
    st = STYLES[style]
    elev = np.radians(rng.uniform(*st["elevation"]))
    azim = rng.uniform(0, 2 * np.pi)
    sun_dir = np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])
    warm = rng.uniform(0.0, 0.15)
    sun_rgb = np.array([1.0 + warm, 0.95, 0.85 - warm]) * rng.uniform(2.2, 3.0)
    ambient = np.array([0.30, 0.36, 0.40]) * rng.uniform(0.8, 1.2)
    sky = np.array([0.80, 0.88, 0.95]) * rng.uniform(0.9, 1.4)
    haze = np.array([0.12, 0.15, 0.13]) * rng.uniform(0.8, 1.3)
    tint = np.asarray(st["tint"]) * (1 + rng.normal(0, st["tint_sd"], 3))
    session = Session(sun_dir=sun_dir, sun_rgb=sun_rgb, ambient_rgb=ambient, sky_rgb=sky, haze_rgb=haze, tint=tint,
                      exposure=float(rng.uniform(*st["exposure"])), canopy=float(rng.uniform(*st["canopy"])),
                      haze_dist=float(rng.uniform(30, 55)))
    return session, float(rng.uniform(*st["density"]))


def make_ground(rng: np.random.Generator, max_slope_deg: float = 7.0) -> Ground:
    slope = np.tan(np.radians(rng.uniform(0, max_slope_deg)))
    direction = rng.uniform(0, 2 * np.pi)
    k = 3
    wavelength = rng.uniform(1.8, 5.0, k)
    heading = rng.uniform(0, np.pi, k)
    kk = 2 * np.pi / wavelength
    return Ground(gx=float(slope * np.cos(direction)), gy=float(slope * np.sin(direction)),
                  amp=rng.uniform(0.015, 0.05, k), kx=kk * np.cos(heading), ky=kk * np.sin(heading),
                  phase=rng.uniform(0, 2 * np.pi, k))


def _cones(centre, axis, half, r0, r1, material, tint, moss) -> Cones:
    n = len(half)
    axis = np.asarray(axis, np.float64).reshape(n, 3)
    axis = axis / np.linalg.norm(axis, axis=1, keepdims=True)
    return Cones(centre=np.asarray(centre, F32).reshape(n, 3), axis=axis.astype(F32),
                 half=np.asarray(half, F32).reshape(n), r0=np.asarray(r0, F32).reshape(n),
                 r1=np.asarray(r1, F32).reshape(n), material=np.broadcast_to(material, n).astype(np.int64),
                 tint=np.asarray(tint, F32).reshape(n, 3), moss=np.broadcast_to(moss, n).astype(F32))


def _ground_z(ground: Ground, x, y) -> np.ndarray:
    return ground.height(np.asarray(x, F32), np.asarray(y, F32))[0].astype(np.float64)


def _tints(rng, n, spread=0.15) -> np.ndarray:
    return (1 + rng.normal(0, spread, (n, 1))) * (1 + rng.normal(0, spread / 3, (n, 3)))


def _side_y(rng, n: int, y_half: float, corridor: float) -> np.ndarray:
    """Lateral positions: most objects crowd the edges of the path (where the camera sees them close)."""
    near = rng.random(n) < 0.6
    band = (corridor + rng.exponential(1.2, n)) * rng.choice([-1.0, 1.0], n)
    return np.where(near, np.clip(band, -y_half, y_half), rng.uniform(-y_half, y_half, n))


def _in_corridor(x, y, half_width: float, clear_until: float) -> np.ndarray:
    return (np.abs(y) < half_width) & (x < clear_until)


def trunks(rng, ground: Ground, x_range, y_half: float, density: float, corridor: float) -> Cones:
    """Standing trunks (slightly leaning cylinders, tapering), none within ``corridor`` of the path."""
    area = (x_range[1] - x_range[0]) * 2 * y_half
    n = rng.poisson(density * area)
    x = rng.uniform(*x_range, n)
    y = _side_y(rng, n, y_half, corridor + 0.3)
    r = np.clip(rng.lognormal(np.log(0.14), 0.45, n), 0.05, 0.45)
    keep = np.abs(y) > corridor + r
    x, y, r = x[keep], y[keep], r[keep]
    n = len(x)
    height = rng.uniform(7, 14, n)
    lean = rng.normal(0, 0.04, (n, 2))
    axis = np.column_stack([lean, np.ones(n)])
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    base = np.column_stack([x, y, _ground_z(ground, x, y) - 0.1])
    # Stacked collinear segments (2 m at most) keep each one's screen rectangle tight.
    k = np.ceil(height / 2.0).astype(np.int64)
    seg = np.repeat(np.arange(n), k)
    j = np.arange(len(seg)) - np.repeat(np.cumsum(k) - k, k)
    f0, f1 = j / k[seg], (j + 1) / k[seg]
    r_base, r_top = r * 1.08, r * 0.75
    length = height[seg] * (f1 - f0)
    centre = base[seg] + axis[seg] * (height[seg] * (f0 + f1) / 2)[:, None]
    return _cones(centre, axis[seg], length / 2, r_base[seg] + (r_top - r_base)[seg] * f0,
                  r_base[seg] + (r_top - r_base)[seg] * f1, BARK, _tints(rng, n)[seg], rng.uniform(0.2, 0.8, n)[seg])


def fallen_logs(rng, ground: Ground, n: int, x_range, y_half: float, corridor: float, clear_until: float,
                material: int = LOG, length=(1.0, 5.0), radius=(0.06, 0.22), max_segment: float = 1.5,
                yaw_range=None) -> Cones:
    """Logs lying on the ground, cut into collinear segments so their screen rectangles stay tight."""
    parts = []
    tries = 0
    while len(parts) < n and tries < 20 * n + 20:
        tries += 1
        length_k = rng.uniform(*length)
        rad = rng.uniform(*radius)
        yaw = rng.uniform(0, np.pi)
        cx, cy = rng.uniform(*x_range), _side_y(rng, 1, y_half, corridor)[0]
        if yaw_range is not None:
            yaw = rng.uniform(*yaw_range)
        d = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        ends = np.array([[cx, cy], [cx, cy]]) + np.outer([-0.5, 0.5], d[:2] * length_k)
        samples = np.linspace(ends[0], ends[1], 12)
        if _in_corridor(samples[:, 0], samples[:, 1], corridor + rad, clear_until).any():
            continue
        z_ends = _ground_z(ground, ends[:, 0], ends[:, 1])
        axis = np.array([ends[1, 0] - ends[0, 0], ends[1, 1] - ends[0, 1], z_ends[1] - z_ends[0]])
        k = int(np.ceil(length_k / max_segment))
        f = (np.arange(k) + 0.5) / k
        start = np.array([ends[0, 0], ends[0, 1], z_ends[0] + rad * 0.85])
        centres = start + f[:, None] * axis
        tint = np.repeat(_tints(rng, 1), k, 0)
        moss = rng.uniform(0.3, 0.9) if material == LOG else 0.0
        parts.append(_cones(centres, np.repeat(axis[None], k, 0), np.full(k, np.linalg.norm(axis) / (2 * k)),
                            np.full(k, rad), np.full(k, rad), material, tint, moss))
    return concat_cones(parts) if parts else empty_cones()


def stumps(rng, ground: Ground, n: int, x_range, y_half: float, corridor: float, clear_until: float,
           material: int = STUMP) -> Cones:
    x = rng.uniform(*x_range, n)
    y = _side_y(rng, n, y_half, corridor)
    r = rng.uniform(0.1, 0.3, n)
    keep = ~_in_corridor(x, y, corridor + r, clear_until)
    x, y, r = x[keep], y[keep], r[keep]
    n = len(x)
    h = rng.uniform(0.12, 0.55, n)
    centre = np.column_stack([x, y, _ground_z(ground, x, y) + h / 2 - 0.05])
    axis = np.column_stack([rng.normal(0, 0.05, (n, 2)), np.ones(n)])
    return _cones(centre, axis, h / 2 + 0.05, r * 1.15, r, material, _tints(rng, n), rng.uniform(0.2, 0.9, n))


def twigs(rng, ground: Ground, n: int, x_range, y_half: float, corridor: float, clear_until: float) -> Cones:
    x = rng.uniform(*x_range, n)
    y = _side_y(rng, n, y_half, corridor)
    length = rng.uniform(0.3, 1.4, n)
    keep = ~_in_corridor(x, y, corridor + length / 2, clear_until)
    x, y, length = x[keep], y[keep], length[keep]
    n = len(x)
    yaw = rng.uniform(0, np.pi, n)
    r = rng.uniform(0.008, 0.03, n)
    centre = np.column_stack([x, y, _ground_z(ground, x, y) + r * 0.7])
    axis = np.column_stack([np.cos(yaw), np.sin(yaw), rng.normal(0, 0.03, n)])
    return _cones(centre, axis, length / 2, r, r * 0.7, TWIG, _tints(rng, n), 0.0)


def rocks(rng, ground: Ground, n: int, x_range, y_half: float, corridor: float, clear_until: float) -> Ellipsoids:
    x = rng.uniform(*x_range, n)
    y = _side_y(rng, n, y_half, corridor)
    rx = rng.uniform(0.08, 0.45, n)
    keep = ~_in_corridor(x, y, corridor + rx * 1.3, clear_until)
    x, y, rx = x[keep], y[keep], rx[keep]
    n = len(x)
    radii = np.column_stack([rx, rx * rng.uniform(0.6, 1.0, n), rx * rng.uniform(0.45, 0.8, n)])
    yaw = rng.uniform(0, np.pi, n)
    centre = np.column_stack([x, y, _ground_z(ground, x, y) + radii[:, 2] * 0.35])
    return _ellipsoids(centre, yaw, radii, ROCK, _tints(rng, n, 0.1), rng.uniform(0.3, 1.0, n))


def bushes(rng, ground: Ground, n: int, x_range, y_half: float, corridor: float, clear_until: float) -> Ellipsoids:
    """Clusters of 4–9 overlapping foliage spheres."""
    parts = []
    for _ in range(n):
        x, y = rng.uniform(*x_range), _side_y(rng, 1, y_half, corridor + 0.4)[0]
        size = rng.uniform(0.3, 0.8)
        if _in_corridor(np.array([x]), np.array([y]), corridor + size * 1.3, clear_until)[0]:
            continue
        m = int(rng.integers(4, 10))
        offs = rng.normal(0, size * 0.45, (m, 3)) * [1, 1, 0.5]
        rad = rng.uniform(0.35, 0.65, m) * size
        cx, cy = x + offs[:, 0], y + offs[:, 1]
        cz = _ground_z(ground, cx, cy) + rad * 0.7 + np.abs(offs[:, 2])
        tint = np.repeat(_tints(rng, 1, 0.2), m, 0) * (1 + rng.normal(0, 0.08, (m, 1)))
        parts.append(_ellipsoids(np.column_stack([cx, cy, cz]), rng.uniform(0, np.pi, m),
                                 np.repeat(rad[:, None], 3, 1) * [1, 1, 0.85], LEAF, tint, 0.0))
    return concat_ellipsoids(parts) if parts else empty_ellipsoids()


def _ellipsoids(centre, yaw, radii, material, tint, moss) -> Ellipsoids:
    n = len(yaw)
    return Ellipsoids(centre=np.asarray(centre, F32), yaw=np.asarray(yaw, F32), radii=np.asarray(radii, F32),
                      material=np.broadcast_to(material, n).astype(np.int64), tint=np.asarray(tint, F32),
                      moss=np.broadcast_to(moss, n).astype(F32))


def empty_cones() -> Cones:
    z = np.zeros((0, 3), F32)
    return Cones(z, z, np.zeros(0, F32), np.zeros(0, F32), np.zeros(0, F32), np.zeros(0, np.int64), z,
                 np.zeros(0, F32))


def empty_ellipsoids() -> Ellipsoids:
    z = np.zeros((0, 3), F32)
    return Ellipsoids(z, np.zeros(0, F32), z, np.zeros(0, np.int64), z, np.zeros(0, F32))


def forest(rng, ground: Ground, session: Session, density: float, path_end: float, clear_until: float,
           clutter: float = 1.0, light_logs_off_path: int = 0, dark_stumps_off_path: int = 0,
           corridor: float = 0.95, logs_across: int = 0, across_from: float | None = None,
           twigs_on_path: bool = False) -> Scene:
    """A forest around a straight path from x = 0 to ``path_end``; nothing in the corridor before ``clear_until``."""
    x_range = (-6.0, path_end + 30.0)
    near = (-2.0, path_end + 12.0)
    c = [
        trunks(rng, ground, x_range, 18.0, density, corridor=max(corridor + 0.3, 1.2)),
        fallen_logs(rng, ground, int(rng.poisson(6 * clutter)) + 2, near, 7.0, corridor, clear_until),
        stumps(rng, ground, int(rng.poisson(4 * clutter)) + 1, near, 6.0, corridor, clear_until),
        twigs(rng, ground, int(rng.poisson(25 * clutter)), near, 5.0, corridor, -1e9 if twigs_on_path else clear_until),
    ]
    if logs_across:
        start = clear_until if across_from is None else across_from
        c.append(fallen_logs(rng, ground, logs_across, (start + 0.3, start + 4.0), 0.3, 0.0, start, LOG,
                             length=(1.5, 4.0), radius=(0.08, 0.25), yaw_range=(np.pi / 2 - 0.5, np.pi / 2 + 0.5)))
    if light_logs_off_path:
        c.append(fallen_logs(rng, ground, light_logs_off_path, near, 6.0, corridor + 0.9, clear_until, LOG_LIGHT,
                             length=(1.0, 3.0), radius=(0.06, 0.14)))
    if dark_stumps_off_path:
        c.append(protrusions(rng, ground, dark_stumps_off_path, near, 6.0, corridor + 0.9, clear_until))
    e = [
        rocks(rng, ground, int(rng.poisson(6 * clutter)) + 1, near, 6.0, corridor, clear_until),
        bushes(rng, ground, int(rng.poisson(5 * clutter)) + 1, near, 8.0, corridor + 0.2, clear_until),
    ]
    return Scene(ground=ground, cones=concat_cones(c), ellipsoids=concat_ellipsoids(e), session=session)


def protrusion_cones(rng, ground: Ground, x: float, y: float) -> Cones:
    """One dark, stubby woody protrusion: a tilted tapering stub with one or two root spurs."""
    k = int(rng.integers(2, 4))
    tilt = np.radians(rng.uniform(5, 40, k))
    yaw = rng.uniform(0, 2 * np.pi, k)
    tilt[1:] = np.radians(rng.uniform(60, 85, k - 1))  # spurs lie low
    axis = np.column_stack([np.sin(tilt) * np.cos(yaw), np.sin(tilt) * np.sin(yaw), np.cos(tilt)])
    length = np.concatenate([[rng.uniform(0.14, 0.32)], rng.uniform(0.10, 0.22, k - 1)])
    r0 = np.concatenate([[rng.uniform(0.05, 0.10)], rng.uniform(0.025, 0.05, k - 1)])
    r1 = r0 * rng.uniform(0.3, 0.6, k)
    z0 = _ground_z(ground, np.array([x]), np.array([y]))[0] - 0.03
    base = np.array([x, y, z0])
    centre = base + axis * (length / 2)[:, None]
    tint = np.repeat(_tints(rng, 1, 0.15), k, 0)
    return _cones(centre, axis, length / 2, r0, r1, PROTRUSION, tint, 0.0)


def protrusions(rng, ground: Ground, n: int, x_range, y_half: float, corridor: float, clear_until: float) -> Cones:
    parts = []
    for _ in range(n):
        x, y = rng.uniform(*x_range), rng.uniform(-y_half, y_half)
        if not _in_corridor(np.array([x]), np.array([y]), corridor, clear_until)[0]:
            parts.append(protrusion_cones(rng, ground, x, y))
    return concat_cones(parts) if parts else empty_cones()


def hazard_log(rng, ground: Ground, x: float) -> Cones:
    """A light-coloured, elongated fallen log lying across the path at distance ``x``."""
    length = rng.uniform(1.6, 3.6)
    rad = rng.uniform(0.07, 0.14)
    yaw = np.pi / 2 + np.radians(rng.uniform(-25, 25))
    cy = rng.uniform(-0.35, 0.35)
    d = np.array([np.cos(yaw), np.sin(yaw)])
    ends = np.array([x, cy]) + np.outer([-0.5, 0.5], d * length)
    z_ends = _ground_z(ground, ends[:, 0], ends[:, 1])
    axis = np.array([*(ends[1] - ends[0]), z_ends[1] - z_ends[0]])
    k = int(np.ceil(length / 1.2))
    f = (np.arange(k) + 0.5) / k
    start = np.array([ends[0, 0], ends[0, 1], z_ends[0] + rad * 0.85])
    tint = np.repeat(_tints(rng, 1, 0.08), k, 0)
    return _cones(start + f[:, None] * axis, np.repeat(axis[None], k, 0), np.full(k, np.linalg.norm(axis) / (2 * k)),
                  np.full(k, rad), np.full(k, rad), LOG_LIGHT, tint, 0.0)
