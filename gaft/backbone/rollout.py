"""Attention rollout (paper Eq. 2, docs/method.md §6), batched and differentiable.

Per block, Ã_l = rownorm(0.5·A_l + 0.5·I); the rollout is Ã_L ··· Ã_1 (newest block on the left) and
only its CLS row is read. The CLS row of a product is e_0ᵀ Ã_L Ã_{L-1} ··· Ã_1, so a row vector
starting at e_0 is multiplied on the right by Ã_L first and Ã_1 last: L vector-matrix products,
O(L·N²), instead of the O(L·N³) full product. Ã is never materialised either: with row sums
s = 0.5·rowsum(A) + 0.5, v·Ã = 0.5·(v/s)·A + 0.5·(v/s).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor


def attention_rollout(
    attentions: Sequence[Tensor],
    num_prefix_tokens: int,
    grid: tuple[int, int],
    out_size: tuple[int, int] | None = (224, 224),
    eps: float = 1e-8,
) -> tuple[Tensor, Tensor]:
    """CLS-to-patch attention rollout.

    Args:
        attentions: per block (oldest first), head-averaged attention ``[B, N, N]``.
        num_prefix_tokens: tokens before the first patch (CLS + prompts); token 0 is CLS.
        grid: patch grid (rows, cols), rows·cols = N − num_prefix_tokens.
        out_size: size R is bilinearly upsampled to (align_corners=False); ``None`` keeps the grid.
        eps: added to the min–max range so a flat map does not divide by zero.

    Returns:
        ``a [B, P]``: raw rollout weights of the patches (CLS row, patch columns), float32.
        ``R [B, H, W]``: per-image min–max normalised ``a`` on the grid, upsampled to ``out_size``.
    """
    if not attentions:
        raise ValueError("attention_rollout needs at least one block's attention")
    shape = attentions[0].shape
    if len(shape) != 3 or shape[1] != shape[2]:
        raise ValueError(f"attentions must be [B, N, N], got {tuple(shape)}")
    for index, attn in enumerate(attentions):
        if attn.shape != shape:
            raise ValueError(f"block {index} attention has shape {tuple(attn.shape)}, block 0 has {tuple(shape)}")
    B, N, _ = shape
    P = N - num_prefix_tokens
    if P != grid[0] * grid[1]:
        raise ValueError(
            f"{N} tokens minus {num_prefix_tokens} prefix tokens = {P} patches, but grid {tuple(grid)} has "
            f"{grid[0] * grid[1]}"
        )

    # rollout in float32 even under autocast: a product of many near-identity matrices
    row = torch.zeros(B, 1, N, dtype=torch.float32, device=attentions[0].device)
    row[:, 0, 0] = 1.0  # e_0, the CLS row
    for attn in reversed(attentions):  # newest block multiplies first
        attn = attn.float()
        scaled = row / (0.5 * attn.sum(dim=-1) + 0.5).unsqueeze(1)  # v / s, [B, 1, N]
        row = 0.5 * (scaled @ attn) + 0.5 * scaled
    a = row[:, 0, num_prefix_tokens:]  # [B, P]

    low = a.amin(dim=1, keepdim=True)
    high = a.amax(dim=1, keepdim=True)
    R = ((a - low) / (high - low + eps)).reshape(B, 1, *grid)  # [B, 1, h, w]
    if out_size is not None:
        R = F.interpolate(R, size=tuple(out_size), mode="bilinear", align_corners=False)
    return a, R[:, 0]
