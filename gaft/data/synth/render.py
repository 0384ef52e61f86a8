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

import cv2
import numpy as np

from gaft.camera import Camera
from gaft.data.synth.exposure import grain, tone_lut, vignette
from gaft.data.synth.materials import CANOPY, MOSS_HI, MOSS_LO, TRAIL
from gaft.data.synth.primitives import prepare
from gaft.data.synth.raycast import FAR, camera_rays, cast_camera, check_grid, coarse_rays, ground_hit, rotate, upsample
from gaft.data.synth.scene import Pose, Scene
from gaft.data.synth.shading import shade_cones, shade_ellipsoids
from gaft.data.synth.sunlight import dapple, shadow_map, sunlit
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
    tex, ses = textures(), scene.session
    prep = prepare(scene)
    H, W, N = cam.height, cam.width, cam.height * cam.width
    rot = pose.rot.astype(F32)
    origin = pose.centre.astype(F32)
    smap = None
    if shadows and (len(scene.cones) or len(scene.ellipsoids)):
        smap = getattr(scene, "_shadows", None)
        if smap is None:  # no map for the sequence: cast one over the 16 m square ahead of the camera
            fwd = pose.rot[:, 2].astype(F32).copy()
            fwd[2] = 0
            fwd /= max(float(np.linalg.norm(fwd)), 1e-6)
            smap = shadow_map(scene, pose.centre + fwd * 7.0, 8.0, 256)
    haze = ses.haze_rgb.astype(F32)
    sun_dir = ses.sun_dir.astype(F32)

    # Ground and sky on the coarse grid.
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
    # The ground's colour is affine in its litter texel (r, g, b): moss and trail mix it with constants and
    # with its own green and red, then light, fog, vignetting, exposure and white balance scale it and haze
    # adds to it. All the coefficients are smooth, so they are built on the coarse grid and each pixel costs
    # a few multiply-adds: plane_i = Σ_c coef_ic · litter_c + const_i. Sky cells have zero coefficients and
    # the sky as constant (its edge blends over one cell). Planes hold tone-curve units.
    sun_rgb, amb_rgb = ses.sun_rgb.astype(F32), ses.ambient_rgb.astype(F32)
    exposure = [F32(ses.exposure * 1024 * ses.tint[i]) for i in range(3)]  # linear → tone-curve units
    vig_c = vignette(cam, coarse=True)
    amb_c = 0.55 + 0.45 * nc[2]
    coef_c, const_c = [], []  # per channel: {litter channel: [h*w]}, [h*w]
    for i in range(3):
        sky = (CANOPY[i] * (0.6 + leaves) * (1 - opening) + F32(ses.sky_rgb[i]) * opening) * (1 - low) + haze[i] * low
        scale = vig_c * exposure[i]
        gain = np.where(hit, (sun_rgb[i] * sun_c + amb_rgb[i] * amb_c) * (1 - fog_c), 0) * scale
        # col = litter_i + moss·(MOSS_LO + ΔMOSS·2.5·litter_g − litter_i), then
        # col += trail·(TRAIL·(0.7 + 2.4·litter_r) − col), then col·gain + haze (or sky)
        kept = gain * (1 - trail_c)
        coef = {i: kept * (1 - moss_c)}
        coef[1] = coef.get(1, 0) + kept * moss_c * F32(2.5 * (MOSS_HI[i] - MOSS_LO[i]))
        coef[0] = coef.get(0, 0) + gain * trail_c * F32(2.4 * TRAIL[i])
        coef_c.append(coef)
        const_c.append(kept * moss_c * MOSS_LO[i] + gain * trail_c * F32(0.7 * TRAIL[i])
                       + np.where(hit, haze[i] * fog_c, sky) * scale)
    inv_t = np.where(hit, 1 / ttc, 0)

    # Full-resolution ground depth, then the primitives on top of it. Upsampled fields are [H, W] views.
    w_up = upsample(inv_t, cam)
    ground = w_up > F32(1 / FAR)
    t_ground = np.where(ground, 1 / np.maximum(w_up, F32(1 / FAR)), F32(np.inf)).astype(F32).ravel()
    t, winners = cast_camera(scene, cam, pose, t_ground)

    # Ground colour everywhere (cheaper than gathering the ground pixels).
    rays = camera_rays(cam)
    tg = np.where(ground.ravel(), t_ground, F32(FAR))
    gx = origin[0] + tg * (rot[0, 0] * rays[0] + rot[0, 1] * rays[1] + rot[0, 2])
    gy = origin[1] + tg * (rot[1, 0] * rays[0] + rot[1, 1] * rays[1] + rot[1, 2])
    litter = tex.litter.sample(gx, gy, level=upsample(level, cam)).reshape(3, H, W)
    planes = []
    for coef, const in zip(coef_c, const_c):
        plane = upsample(const, cam) + litter[0] * upsample(coef[0], cam)
        for c in (1, 2):
            if c in coef:
                plane += litter[c] * upsample(coef[c], cam)
        planes.append(plane.ravel())

    kind = np.zeros(N, np.int8)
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

    # Sensor grain (2×2 blocks), then the tone curve.
    gy0, gx0 = (2 * int(v) for v in rng.integers(0, 1024 - max(H, W) // 2, 2))
    noise = grain()[gy0:gy0 + H, gx0:gx0 + W]
    lut = tone_lut()
    channels = []
    for plane in planes:
        q = plane.reshape(H, W)
        q += noise
        channels.append(np.take(lut, q.astype(np.int32), mode="clip"))
    colour = cv2.merge(channels[::-1] if bgr else channels)
    return colour, t.reshape(H, W), kind.reshape(H, W)
