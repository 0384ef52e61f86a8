"""Procedural textures of the synthetic forest: tileable tables built once per process, sampled by lookup.

Every table is periodic (index arithmetic wraps with ``& (size - 1)``) and comes with a mip chain, so a
sample far from the camera reads a pre-averaged texel instead of aliasing into noise. Tables are
built from a fixed seed: they are part of the renderer, like a texture file shipped with a game, and
scene randomness (layout, session, sensor noise) comes from the dataset seed.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

TEXTURE_SEED = 20240611


@dataclass(frozen=True)
class MipTexture:
    """A square tileable texture (grey or RGB) with its mip chain flattened into one lookup table per channel."""

    data: np.ndarray  # [C, sum of level sizes²] float32 (C = 1 grey, 3 RGB)
    offsets: np.ndarray  # [L] int32 start of each level in ``data``
    size: int  # side of level 0 (a power of two)
    texel: float  # metres (or texture units) per level-0 texel
    colour: bool

    @property
    def levels(self) -> int:
        return len(self.offsets)

    def level_of(self, footprint: np.ndarray | float) -> np.ndarray:
        """Integer mip level [N] whose texel matches ``footprint`` (the size of a pixel on the surface)."""
        # floor(log2(footprint / texel)) is the float32 exponent field; below one texel it is level 0.
        ratio = np.ravel(np.asarray(footprint, dtype=np.float32)) * np.float32(1 / self.texel)
        lvl = (ratio.view(np.int32) >> 23) - 127
        return np.clip(lvl, 0, self.levels - 1, out=lvl)

    def sample(self, u: np.ndarray, v: np.ndarray, footprint: np.ndarray | float | None = None,
               level: np.ndarray | None = None) -> np.ndarray:
        """Nearest-texel lookup at texture coordinates ``u, v`` (any shape, N values) → grey [N] or RGB [3, N].

        ``footprint`` (the size of a pixel on the surface, in texture units, see :meth:`level_of`) or
        ``level`` (a mip level ≥ 0, float or integer) picks the mip level whose texel matches the pixel, so
        distant samples do not alias.
        """
        inv = np.float32(1 / self.texel)
        # Level-0 texel indices; floor(i / 2^l) is the arithmetic shift i >> l, negatives included.
        iu = np.floor(np.ravel(u) * inv).astype(np.int32)
        iv = np.floor(np.ravel(v) * inv).astype(np.int32)
        if level is None and footprint is None:  # level 0 everywhere
            iu &= np.int32(self.size - 1)
            iv &= np.int32(self.size - 1)
            iv *= np.int32(self.size)
        else:
            lvl = self.level_of(footprint) if level is None else np.minimum(
                np.ravel(level).astype(np.int32), self.levels - 1)
            iu >>= lvl
            iv >>= lvl
            side = np.right_shift(np.int32(self.size), lvl)
            wrap = side - 1  # ``& (side - 1)`` wraps the tile
            iu &= wrap
            iv &= wrap
            iv *= side
            iv += np.take(self.offsets, lvl)
        iv += iu
        if not self.colour:
            return np.take(self.data[0], iv)
        out = np.empty((3, iv.size), np.float32)
        for c in range(3):
            np.take(self.data[c], iv, out=out[c])
        return out


def _mip(tile: np.ndarray, texel: float, min_side: int = 8) -> MipTexture:
    tile = tile.astype(np.float32)
    colour = tile.ndim == 3
    channels = tile.shape[2] if colour else 1
    levels, offsets, start = [], [], 0
    level = tile.reshape(tile.shape[0], tile.shape[1], channels)
    while level.shape[0] >= min_side:
        flat = level.reshape(-1, channels)
        levels.append(flat)
        offsets.append(start)
        start += flat.shape[0]
        half = level.shape[0] // 2
        level = cv2.resize(level, (half, half), interpolation=cv2.INTER_AREA).reshape(half, half, channels)
    data = np.ascontiguousarray(np.concatenate(levels).T)  # [C, texels]
    return MipTexture(data, np.asarray(offsets, dtype=np.int32), tile.shape[0], texel, colour)


def value_noise(rng: np.random.Generator, size: int, octaves: tuple[int, ...], gains: tuple[float, ...],
                stretch: tuple[float, float] = (1.0, 1.0)) -> np.ndarray:
    """Periodic fractal value noise [size, size] in [0, 1]: random lattices bicubically resized and summed.

    ``octaves`` are lattice cell counts across the tile; ``stretch`` divides the lattice count along
    (rows, cols) to make grain (bark fibres run along rows when rows are stretched).
    """
    out = np.zeros((size, size), dtype=np.float32)
    for cells, gain in zip(octaves, gains):
        ny = max(1, int(round(cells / stretch[0])))
        nx = max(1, int(round(cells / stretch[1])))
        lattice = rng.random((ny, nx), dtype=np.float32)
        # Pad periodically so the bicubic resize of the wrapped lattice is seamless across the tile edge.
        padded = np.pad(lattice, 2, mode="wrap")
        scale_y, scale_x = size / ny, size / nx
        big = cv2.resize(padded, (int(round((nx + 4) * scale_x)), int(round((ny + 4) * scale_y))),
                         interpolation=cv2.INTER_CUBIC)
        oy, ox = int(round(2 * scale_y)), int(round(2 * scale_x))
        out += gain * big[oy:oy + size, ox:ox + size]
    out -= out.min()
    out /= max(float(out.max()), 1e-6)
    return out


def _leaf_litter(rng: np.random.Generator, size: int = 1024) -> np.ndarray:
    """Colour tile [size, size, 3] in linear RGB: soil, then overlapping leaves, twigs and needles."""
    soil = value_noise(rng, size, (8, 32, 128), (0.5, 0.3, 0.2))
    base = np.array([0.050, 0.032, 0.018], np.float32)
    canvas = (base * (0.6 + 0.8 * soil[..., None])).astype(np.float32)
    palette = np.array([
        [0.20, 0.12, 0.06], [0.15, 0.09, 0.045], [0.25, 0.17, 0.09], [0.11, 0.07, 0.04],
        [0.27, 0.21, 0.12], [0.09, 0.06, 0.035], [0.18, 0.14, 0.08], [0.22, 0.11, 0.05],
        [0.14, 0.12, 0.07], [0.08, 0.07, 0.05],
    ], np.float32)
    n_leaves = 9000
    centres = rng.random((n_leaves, 2)) * size
    axes = np.stack([rng.uniform(6, 17, n_leaves), rng.uniform(3, 7, n_leaves)], 1)
    angles = rng.uniform(0, 180, n_leaves)
    colours = palette[rng.integers(0, len(palette), n_leaves)] * rng.uniform(0.55, 1.15, (n_leaves, 1))
    # A shape is drawn again shifted by -size along each axis it overhangs, so the tile wraps; shapes that
    # stay inside the canvas (most of them) are drawn once.
    shifts = [[(dx, dy) for dx in ((0, -size) if wrap_x else (0,)) for dy in ((0, -size) if wrap_y else (0,))]
              for wrap_x in (False, True) for wrap_y in (False, True)]
    reach = axes[:, 0] + 2
    wraps = 2 * (centres[:, 0] + reach > size) + (centres[:, 1] + reach > size)
    for k in range(n_leaves):
        colour = tuple(float(c) for c in colours[k])
        shade = tuple(float(c) * 0.45 for c in colours[k])
        ax = (int(axes[k, 0]), int(axes[k, 1]))
        for dx, dy in shifts[wraps[k]]:
            centre = (int(centres[k, 0]) + dx, int(centres[k, 1]) + dy)
            # A darker rim under each leaf reads as the gap between stacked leaves.
            cv2.ellipse(canvas, centre, (ax[0] + 1, ax[1] + 1), angles[k], 0, 360, shade, -1, cv2.LINE_AA)
            cv2.ellipse(canvas, centre, ax, angles[k], 0, 360, colour, -1, cv2.LINE_AA)
            cv2.line(canvas, centre, centre, shade, 1)
    n_twigs = 260
    starts = rng.random((n_twigs, 2)) * size
    lengths = rng.uniform(20, 90, n_twigs)
    dirs = rng.uniform(0, 2 * np.pi, n_twigs)
    for k in range(n_twigs):
        a = starts[k]
        b = a + lengths[k] * np.array([np.cos(dirs[k]), np.sin(dirs[k])])
        colour = (0.20, 0.13, 0.07) if k % 3 else (0.08, 0.05, 0.03)
        for dx in (0, -size):
            for dy in (0, -size):
                p0 = (int(a[0]) + dx, int(a[1]) + dy)
                p1 = (int(b[0]) + dx, int(b[1]) + dy)
                cv2.line(canvas, p0, p1, colour, int(rng.integers(2, 4)), cv2.LINE_AA)
    # Fine grain on top so close-up litter is not flat colour.
    grain = value_noise(rng, size, (256,), (1.0,))
    canvas *= (0.8 + 0.4 * grain[..., None])
    return canvas


@dataclass(frozen=True)
class TextureSet:
    litter: MipTexture  # colour, metres
    patches: MipTexture  # grey, metres: moss/soil patches on the ground, canopy light
    bark: MipTexture  # grey, (arc length, axis) in metres; fibres along the axis
    fine: MipTexture  # grey, isotropic detail for rocks, leaves and wood
    holes: MipTexture  # grey, pixels: depth dropout blobs


@lru_cache(maxsize=1)
def textures() -> TextureSet:
    """The process-wide texture tables (built on first use, about 0.3 s)."""
    rng = np.random.default_rng(TEXTURE_SEED)
    litter = _mip(_leaf_litter(rng), texel=0.0017)
    patches = _mip(value_noise(rng, 512, (4, 8, 16, 32), (0.45, 0.3, 0.15, 0.1)), texel=0.04)
    bark_tile = value_noise(rng, 256, (8, 32, 96), (0.35, 0.4, 0.25), stretch=(6.0, 1.0))
    bark = _mip(bark_tile, texel=0.004)
    fine = _mip(value_noise(rng, 256, (8, 24, 64), (0.4, 0.35, 0.25)), texel=0.004)
    holes = _mip(value_noise(rng, 512, (16, 48), (0.7, 0.3)), texel=1.0)
    return TextureSet(litter=litter, patches=patches, bark=bark, fine=fine, holes=holes)
