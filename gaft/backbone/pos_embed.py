"""Position embeddings at any input size: the resize rules of the weights' formats and a per-size cache.

A backbone keeps the position grid its weights store (37×37 in the 518 px release; its own grid when
random) and resamples it for every input grid, from that stored grid, by the rule of the weights'
own code (docs/method.md §5, D5.2, D5.6): Meta's ``interpolate_pos_encoding`` for the plain release
models (``scale_factor`` with ``interpolate_offset`` 0.1), interpolation by size with antialias for
its register models and timm, by size without antialias for Hugging Face ``Dinov2Model``. Resampling
from the stored grid, not from a working grid resized once, is what makes the features at another
size the ones the weights' authors compute.

:class:`PosEmbedCache` keeps one resampled grid per input size, so the working size costs one
lookup after its first forward.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

POS_EMBED_INTERPOLATIONS = ("release", "size")
RELEASE_INTERPOLATE_OFFSET = 0.1  # DINOv2's ``interpolate_offset`` (plain models of the release)


def square_grid(count: int) -> tuple[int, int] | None:
    """``(s, s)`` when ``count`` patch entries form a square grid, else ``None``."""
    side = math.isqrt(count)
    return (side, side) if side * side == count and side > 0 else None


def resize_pos_embed(
    pos_embed: Tensor,
    grid: tuple[int, int],
    source_grid: tuple[int, int] | None = None,
    *,
    interpolation: str = "size",
    antialias: bool = False,
) -> Tensor:
    """Resize a position embedding ``[1, 1 + h*w, D]`` from ``source_grid`` to ``grid`` (bicubic).

    ``source_grid`` defaults to the square grid implied by the entry count. The CLS entry is kept as it
    is. Interpolation runs in float32 because bicubic resampling in half precision shifts the embeddings.
    The same grid returns ``pos_embed`` itself, as every format's own code short-cuts it.

    Args:
        interpolation: how the sampling positions are set:
            ``size``: ``F.interpolate(size=grid)``, source row ``(i + 0.5)·h0/h − 0.5`` (transformers, timm);
            ``release``: the DINOv2 release's rule for its plain models,
            ``F.interpolate(scale_factor=((h + 0.1)/h0, (w + 0.1)/w0))``: the output size is still ``grid``
            but the sampling uses the offset scale, source row ``(i + 0.5)·h0/(h + 0.1) − 0.5``.
        antialias: ``F.interpolate``'s antialias (timm and the release's register models use it).
    """
    if interpolation not in POS_EMBED_INTERPOLATIONS:
        raise ValueError(
            f"unknown position-embedding interpolation {interpolation!r}; expected one of "
            f"{', '.join(POS_EMBED_INTERPOLATIONS)}"
        )
    prefix, patch = pos_embed[:, :1], pos_embed[:, 1:]
    count, dim = patch.shape[1], patch.shape[2]
    if source_grid is None:
        source_grid = square_grid(count)
        if source_grid is None:
            raise ValueError(f"position embedding has {count} patch entries, not a square grid; cannot resize")
    grid = (int(grid[0]), int(grid[1]))
    if tuple(source_grid) == grid:
        return pos_embed
    patch = patch.reshape(1, *source_grid, dim).permute(0, 3, 1, 2).float()  # [1, D, h0, w0]
    if interpolation == "release":
        scale = tuple((g + RELEASE_INTERPOLATE_OFFSET) / s for g, s in zip(grid, source_grid))
        patch = F.interpolate(patch, scale_factor=scale, mode="bicubic", align_corners=False, antialias=antialias)
        if tuple(patch.shape[-2:]) != grid:  # floor(s·(g + 0.1)/s) = g unless rounding goes badly wrong
            raise RuntimeError(f"release interpolation gave grid {tuple(patch.shape[-2:])}, expected {grid}")
    else:
        patch = F.interpolate(patch, size=grid, mode="bicubic", align_corners=False, antialias=antialias)
    patch = patch.to(pos_embed.dtype).permute(0, 2, 3, 1).reshape(1, grid[0] * grid[1], dim)
    return torch.cat([prefix, patch], dim=1)


class PosEmbedCache:
    """Resampled position embeddings, one per input grid, valid while the stored embedding is unchanged.

    An entry is keyed on the stored tensor's identity, version counter (bumped by every in-place
    update: an optimiser step, ``load_state_dict``), dtype and device, so a stale grid is never
    returned. Nothing is cached while a gradient must flow into the stored embedding, or while
    ``torch.compile`` traces (its graph computes the resize itself).
    """

    def __init__(self) -> None:
        self._entries: dict[tuple[int, int], tuple[tuple, Tensor]] = {}

    def clear(self) -> None:
        self._entries.clear()

    def __len__(self) -> int:
        return len(self._entries)

    def get(self, stored: Tensor, grid: tuple[int, int], source_grid: tuple[int, int], interpolation: str,
            antialias: bool) -> Tensor:
        """``stored`` ``[1, 1 + h0*w0, D]`` resampled to ``grid`` (``stored`` itself at its own grid)."""
        if tuple(grid) == tuple(source_grid):
            return stored
        if (stored.requires_grad and torch.is_grad_enabled()) or torch.compiler.is_compiling():
            return resize_pos_embed(stored, grid, source_grid, interpolation=interpolation, antialias=antialias)
        key = (id(stored), stored.data_ptr(), stored._version, stored.dtype, stored.device, interpolation,
               bool(antialias))
        hit = self._entries.get(grid)
        if hit is not None and hit[0] == key:
            return hit[1]
        with torch.no_grad():
            value = resize_pos_embed(stored, grid, source_grid, interpolation=interpolation, antialias=antialias)
        self._entries[grid] = (key, value)
        return value
