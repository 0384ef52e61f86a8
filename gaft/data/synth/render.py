"""One frame of the synthetic forest: ray casting, shading, sunlight and exposure put together.

1. The ground heightfield is intersected on a coarse grid of rays (every 4th pixel; ``raycast``) and
   everything smooth about the ground (inverse depth, shading, shadow, fog, mip level, sky colour) is
   bilinearly upsampled. Inverse depth of a plane is affine in pixel coordinates, so on the planar
   corridor the upsampled depth is exact.
2. The primitives are z-buffered over the ground depth (``raycast``): projected to pixel rectangles,
   near to far in a few batches, occlusion-culled against the z-buffer, intersected in one pass.
3. Full-resolution work is the leaf-litter lookup of the ground and the shading of the pixels each
   primitive won (``shading``; compact index arrays, never a masked pass over the image). Sun shadows
   come from an orthographic shadow map cast once per sequence from the sun (``sunlight``); dappled
   canopy light, sky, haze, vignetting, grain and a filmic tone curve (``exposure``) finish the picture.

Performance notes (they decide how the code is written): arrays are float32 and component-first
([3, N]); per-element gathers use ``np.take`` (several times faster than fancy indexing) and per-primitive
constants reach their pixels by ``np.repeat`` over runs, because pairs and winners stay grouped by
primitive; 3×3 rotations of long arrays are written out, since a BLAS product would wake its thread pool
and spend more CPU than the arithmetic.
"""

from __future__ import annotations

from typing import NamedTuple

import cv2
import numpy as np

from gaft.camera import Camera
from gaft.data.synth.exposure import grain, tone_lut, vignette
from gaft.data.synth.materials import CANOPY, MOSS_HI, MOSS_LO, TRAIL
from gaft.data.synth.primitives import prepare
from gaft.data.synth.raycast import FAR, camera_rays, cast_camera, check_grid, coarse_rays, ground_hit, rotate, upsample
from gaft.data.synth.scene import Pose, Scene, Session
from gaft.data.synth.shading import shade_cones, shade_ellipsoids
from gaft.data.synth.sunlight import ShadowMap, dapple, shadow_map, sunlit
from gaft.data.synth.textures import textures

F32 = np.float32


def render_tables() -> None:
    """Build the renderer's process-wide tables (textures, grain, tone curve) ahead of the first frame."""
    textures()
    grain()
    tone_lut()


def render(scene: Scene, cam: Camera, pose: Pose, rng: np.random.Generator, shadows: bool = True,
           bgr: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render one frame → (colour uint8 [H, W, 3], z-depth float32 [H, W] (inf = sky), kind int8 [H, W]).

    The colour image is in RGB order, or BGR (OpenCV's, ready for ``cv2.imencode``) when ``bgr``.
    ``kind``: 0 ground or sky, 1 cone primitive, 2 ellipsoid primitive.
    """
    check_grid(cam)
    H, W = cam.height, cam.width
    ses = scene.session
    exposure = [F32(ses.exposure * 1024 * ses.tint[i]) for i in range(3)]  # linear → tone-curve units
    smap = _sequence_shadows(scene, pose) if shadows else None
    coarse = _coarse_ground(scene, cam, pose, smap)
    coef_c, const_c = _ground_planes(coarse, ses, cam, exposure)

    # Full-resolution ground depth, then the primitives on top of it. Upsampled fields are [H, W] views.
    w_up = upsample(coarse.inv_t, cam)
    ground = w_up > F32(1 / FAR)
    t_ground = np.where(ground, 1 / np.maximum(w_up, F32(1 / FAR)), F32(np.inf)).astype(F32).ravel()
    t, winners = cast_camera(scene, cam, pose, t_ground)

    planes = _ground_colour(cam, pose, ground, t_ground, coarse.level, coef_c, const_c)
    kind = _shade_primitives(scene, cam, pose, winners, smap, planes, exposure)
    return _develop(planes, cam, rng, bgr), t.reshape(H, W), kind.reshape(H, W)


def _sequence_shadows(scene: Scene, pose: Pose) -> ShadowMap | None:
    """The sequence's sun shadow map, or one cast over the 16 m square ahead of the camera; None without
    primitives (nothing casts a shadow)."""
    if not (len(scene.cones) or len(scene.ellipsoids)):
        return None
    smap = getattr(scene, "_shadows", None)
    if smap is None:  # no map for the sequence: cast one over the 16 m square ahead of the camera
        fwd = pose.rot[:, 2].astype(F32).copy()
        fwd[2] = 0
        fwd /= max(float(np.linalg.norm(fwd)), 1e-6)
        smap = shadow_map(scene, pose.centre + fwd * 7.0, 8.0, 256)
    return smap


class _Coarse(NamedTuple):
    """Ground and sky fields on the coarse grid, each [h*w] float32 (``hit`` bool)."""

    hit: np.ndarray  # the ray meets the ground within FAR
    inv_t: np.ndarray  # inverse z-depth of the ground, 0 for sky
    level: np.ndarray  # mip level of the litter texture
    sun: np.ndarray  # direct sunlight (n·l, shadow, dapple)
    amb: np.ndarray  # ambient (sky visibility of the normal)
    fog: np.ndarray  # haze fraction along the ray
    moss: np.ndarray  # moss cover
    trail: np.ndarray  # trail cover
    leaves: np.ndarray  # canopy texture seen in the ray's direction
    opening: np.ndarray  # sky seen through the canopy
    low: np.ndarray  # weight of the haze near the horizon


def _coarse_ground(scene: Scene, cam: Camera, pose: Pose, smap: ShadowMap | None) -> _Coarse:
    """Intersect the coarse grid of rays with the ground and build its smooth fields (see :class:`_Coarse`)."""
    tex, ses = textures(), scene.session
    rot, origin = pose.rot.astype(F32), pose.centre.astype(F32)
    sun_dir = ses.sun_dir.astype(F32)
    cr = coarse_rays(cam)
    Dc = np.stack(rotate(rot, cr[0], cr[1], cr[2]))
    tc = ground_hit(scene.ground, origin, Dc)
    hit = np.isfinite(tc)
    ttc = np.where(hit, tc, F32(FAR))
    Pc = tuple(origin[i] + ttc * Dc[i] for i in range(3))
    _, hx, hy = scene.ground.height(Pc[0], Pc[1])
    inv = 1 / np.sqrt(hx * hx + hy * hy + 1)
    nc = (-hx * inv, -hy * inv, inv)  # ground normal
    dnorm = np.sqrt((Dc * Dc).sum(0))
    slant = np.maximum(np.abs(nc[0] * Dc[0] + nc[1] * Dc[1] + nc[2] * Dc[2]) / dnorm, 0.15)
    level = np.log2(np.maximum(ttc / (F32(cam.fx) * slant * F32(tex.litter.texel)), 1.0))
    ndl = np.maximum(sun_dir[0] * nc[0] + sun_dir[1] * nc[1] + sun_dir[2] * nc[2], 0)
    sun_c = ndl * sunlit(smap, Pc) * dapple(scene, Pc)
    fog_c = 1 - np.exp(-ttc * dnorm / F32(ses.haze_dist))
    patch = tex.patches.sample(Pc[0] * F32(0.7) + F32(13.0), Pc[1] * F32(0.7))
    moss_c = np.clip((patch - 0.62) * 5, 0, 1) * F32(0.8)
    trail_c = np.clip(1.0 - np.abs(Pc[1]) / 0.5, 0, 1) * np.clip(patch * 1.6 - 0.2, 0, 1) * F32(0.55)
    elev = np.clip(Dc[2] / dnorm, -0.2, 1.0)
    leaves = tex.patches.sample(Dc[0] / dnorm / (elev + 0.35) * 14.0, Dc[1] / dnorm / (elev + 0.35) * 14.0)
    opening = np.clip((leaves - (1.0 - ses.canopy * 0.9)) / 0.15, 0, 1)
    low = np.clip(1 - elev * 4, 0, 1)  # near the horizon the forest fades into haze
    amb_c = 0.55 + 0.45 * nc[2]
    inv_t = np.where(hit, 1 / ttc, 0)
    return _Coarse(hit, inv_t, level, sun_c, amb_c, fog_c, moss_c, trail_c, leaves, opening, low)


def _ground_planes(g: _Coarse, ses: Session, cam: Camera, exposure: list) -> tuple[list[dict], list[np.ndarray]]:
    """Per channel, the coarse coefficients of the ground colour on its litter texel → (coef_c, const_c).

    The ground's colour is affine in its litter texel (r, g, b): moss and trail mix it with constants and
    with its own green and red, then light, fog, vignetting, exposure and white balance scale it and haze
    adds to it. All the coefficients are smooth, so they are built on the coarse grid and each pixel costs
    a few multiply-adds: plane_i = Σ_c coef_ic · litter_c + const_i. Sky cells have zero coefficients and
    the sky as constant (its edge blends over one cell). Planes hold tone-curve units.
    """
    haze = ses.haze_rgb.astype(F32)
    sun_rgb, amb_rgb = ses.sun_rgb.astype(F32), ses.ambient_rgb.astype(F32)
    vig_c = vignette(cam, coarse=True)
    hit, leaves, opening, low, moss_c, trail_c = g.hit, g.leaves, g.opening, g.low, g.moss, g.trail
    coef_c, const_c = [], []  # per channel: {litter channel: [h*w]}, [h*w]
    for i in range(3):
        sky = (CANOPY[i] * (0.6 + leaves) * (1 - opening) + F32(ses.sky_rgb[i]) * opening) * (1 - low) + haze[i] * low
        scale = vig_c * exposure[i]
        gain = np.where(hit, (sun_rgb[i] * g.sun + amb_rgb[i] * g.amb) * (1 - g.fog), 0) * scale
        # col = litter_i + moss·(MOSS_LO + ΔMOSS·2.5·litter_g − litter_i), then
        # col += trail·(TRAIL·(0.7 + 2.4·litter_r) − col), then col·gain + haze (or sky)
        kept = gain * (1 - trail_c)
        coef = {i: kept * (1 - moss_c)}
        coef[1] = coef.get(1, 0) + kept * moss_c * F32(2.5 * (MOSS_HI[i] - MOSS_LO[i]))
        coef[0] = coef.get(0, 0) + gain * trail_c * F32(2.4 * TRAIL[i])
        coef_c.append(coef)
        const_c.append(kept * moss_c * MOSS_LO[i] + gain * trail_c * F32(0.7 * TRAIL[i])
                       + np.where(hit, haze[i] * g.fog, sky) * scale)
    return coef_c, const_c


def _ground_colour(cam: Camera, pose: Pose, ground: np.ndarray, t_ground: np.ndarray, level: np.ndarray,
                   coef_c: list[dict], const_c: list[np.ndarray]) -> list[np.ndarray]:
    """Ground colour planes [3 × H*W] in tone-curve units, everywhere (cheaper than gathering the ground
    pixels): the litter texel under each pixel through the upsampled coefficients."""
    tex = textures()
    rot, origin = pose.rot.astype(F32), pose.centre.astype(F32)
    rays = camera_rays(cam)
    tg = np.where(ground.ravel(), t_ground, F32(FAR))
    gx = origin[0] + tg * (rot[0, 0] * rays[0] + rot[0, 1] * rays[1] + rot[0, 2])
    gy = origin[1] + tg * (rot[1, 0] * rays[0] + rot[1, 1] * rays[1] + rot[1, 2])
    litter = tex.litter.sample(gx, gy, level=upsample(level, cam)).reshape(3, cam.height, cam.width)
    planes = []
    for coef, const in zip(coef_c, const_c):
        plane = upsample(const, cam) + litter[0] * upsample(coef[0], cam)
        for c in (1, 2):
            if c in coef:
                plane += litter[c] * upsample(coef[c], cam)
        planes.append(plane.ravel())
    return planes


def _shade_primitives(scene: Scene, cam: Camera, pose: Pose, winners: dict, smap: ShadowMap | None,
                      planes: list[np.ndarray], exposure: list) -> np.ndarray:
    """Shade the pixels each primitive won into ``planes`` (in place) → kind int8 [H*W]."""
    ses, prep = scene.session, prepare(scene)
    rot, origin = pose.rot.astype(F32), pose.centre.astype(F32)
    haze, sun_dir = ses.haze_rgb.astype(F32), ses.sun_dir.astype(F32)
    sun_rgb, amb_rgb = ses.sun_rgb.astype(F32), ses.ambient_rgb.astype(F32)
    rays = camera_rays(cam)
    kind = np.zeros(cam.height * cam.width, np.int8)
    falloff = vignette(cam)
    for k, (pix, prim, tp, cap) in winners.items():
        kind[pix] = k
        u, v = np.take(rays[0], pix), np.take(rays[1], pix)
        Dp = rotate(rot, u, v, F32(1))
        P = tuple(origin[i] + tp * Dp[i] for i in range(3))
        footprint = tp * F32(1 / cam.fx)
        albedo, normal = (shade_cones(prep, prim, cap, P, footprint) if k == 1
                          else shade_ellipsoids(prep, prim, P, footprint))
        sun = np.maximum(sun_dir[0] * normal[0] + sun_dir[1] * normal[1] + sun_dir[2] * normal[2], 0)
        sun *= sunlit(smap, P)
        sun *= dapple(scene, P)
        amb = 0.55 + 0.45 * normal[2]
        clear = np.exp(-tp * np.sqrt(u * u + v * v + 1) * F32(1 / ses.haze_dist))  # 1 - fog over the ray's length
        vig = np.take(falloff, pix)
        for i in range(3):
            value = albedo[i] * (sun_rgb[i] * sun + amb_rgb[i] * amb)
            value *= clear
            value += haze[i] * (1 - clear)
            value *= vig * exposure[i]
            np.put(planes[i], pix, value)
    return kind


def _develop(planes: list[np.ndarray], cam: Camera, rng: np.random.Generator, bgr: bool) -> np.ndarray:
    """Sensor grain (2×2 blocks) on the planes (in place), then the tone curve → uint8 [H, W, 3]."""
    H, W = cam.height, cam.width
    gy0, gx0 = (2 * int(v) for v in rng.integers(0, 1024 - max(H, W) // 2, 2))
    noise = grain()[gy0:gy0 + H, gx0:gx0 + W]
    lut = tone_lut()
    channels = []
    for plane in planes:
        q = plane.reshape(H, W)
        q += noise
        channels.append(np.take(lut, q.astype(np.int32), mode="clip"))
    return cv2.merge(channels[::-1] if bgr else channels)
