"""Heads and losses of backbone pretraining (docs/method.md §16): geometry regression and distillation.

Both heads are linear on the backbone's final-normed tokens and are dropped after training, so what
the objective asks of the tokens must be *linearly* readable from them, as it is for the Stage 2 probe.

- :class:`GeometryHead`: patch tokens ``[B, P, D]`` → per-patch ``[B, 5, h, w]`` (inverse depth,
  normal, height; channels of :mod:`gaft.priors.targets`). :func:`geometry_loss` is a masked smooth-L1
  on inverse depth and height (each in its own scale) plus ``1 − cos`` on the normal.
- :class:`DistillHead`: student CLS and patch tokens → the teacher's width; :func:`distill_loss` is
  ``1 − cos`` on CLS plus the mean ``1 − cos`` over patches (the patch-token half of how DINOv2 distils
  its small models, without their iBOT/DINO prototype heads, which a release file does not hold).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

# a typical spread of each target, so that the three terms start near the same size
INVERSE_DEPTH_SCALE = 0.5  # 1/m
HEIGHT_SCALE = 0.25  # m


class GeometryHead(nn.Module):
    """Linear map of each patch token to the 5 geometry channels."""

    def __init__(self, dim: int, channels: int = 5) -> None:
        super().__init__()
        self.proj = nn.Linear(dim, channels)

    def forward(self, patches: Tensor, grid: tuple[int, int]) -> Tensor:
        B, P, _ = patches.shape
        out = self.proj(patches)  # [B, P, C]
        return out.transpose(1, 2).reshape(B, -1, *grid)  # [B, C, h, w]


def _masked_mean(loss: Tensor, mask: Tensor) -> Tensor:
    return (loss * mask).sum() / mask.sum().clamp_min(1.0)


def geometry_loss(pred: Tensor, target: Tensor, masks: Tensor) -> dict[str, Tensor]:
    """Per-term and total loss. ``pred``, ``target`` [B, 5, h, w]; ``masks`` [B, 3, h, w] (depth, normal, height).

    Terms are means over the cells their mask keeps, so a frame without a ground plane still teaches
    depth and normals.
    """
    depth = F.smooth_l1_loss(pred[:, 0] / INVERSE_DEPTH_SCALE, target[:, 0] / INVERSE_DEPTH_SCALE, reduction="none")
    normal = 1.0 - F.cosine_similarity(pred[:, 1:4], target[:, 1:4], dim=1, eps=1e-6)
    height = F.smooth_l1_loss(pred[:, 4] / HEIGHT_SCALE, target[:, 4] / HEIGHT_SCALE, reduction="none")
    terms = {"depth": _masked_mean(depth, masks[:, 0]), "normal": _masked_mean(normal, masks[:, 1]),
             "height": _masked_mean(height, masks[:, 2])}
    terms["geometry"] = terms["depth"] + terms["normal"] + terms["height"]
    return terms


class DistillHead(nn.Module):
    """Student width → teacher width, one linear map for CLS and one for the patch tokens."""

    def __init__(self, student_dim: int, teacher_dim: int) -> None:
        super().__init__()
        self.cls = nn.Linear(student_dim, teacher_dim)
        self.patches = nn.Linear(student_dim, teacher_dim)

    def forward(self, cls: Tensor, patches: Tensor) -> tuple[Tensor, Tensor]:
        return self.cls(cls), self.patches(patches)


def distill_loss(student_cls: Tensor, student_patches: Tensor, teacher_cls: Tensor,
                 teacher_patches: Tensor) -> dict[str, Tensor]:
    """``1 − cos`` on CLS [B, D] and on every patch [B, P, D] (same grid: the student and teacher share patch 14)."""
    if student_patches.shape != teacher_patches.shape:
        raise ValueError(f"student patches {tuple(student_patches.shape)} and teacher patches "
                         f"{tuple(teacher_patches.shape)} differ: the two need the same patch size and image size")
    cls = (1.0 - F.cosine_similarity(student_cls, teacher_cls, dim=-1)).mean()
    patches = (1.0 - F.cosine_similarity(student_patches, teacher_patches, dim=-1)).mean()
    return {"distill_cls": cls, "distill_patches": patches, "distill": cls + patches}


def prediction_grid(images: Tensor, pred: Tensor, target: Tensor, masks: Tensor) -> Tensor:
    """A [3, rows·S, 5·S] image for TensorBoard: RGB | inverse depth (target, pred) | height (target, pred).

    ``images`` are the de-normalised RGB [B, 3, S, S] in [0, 1]; maps are min–max scaled per row over the
    target's valid cells and upsampled (nearest) to S.
    """
    B, _, S, _ = images.shape
    rows = []
    for b in range(B):
        tiles = [images[b]]
        for channel, mask in ((0, 0), (4, 2)):
            t, p, m = target[b, channel], pred[b, channel], masks[b, mask] > 0
            ref = t[m] if m.any() else t.flatten()
            low, high = ref.min(), ref.max()
            for value in (torch.where(m, t, low), p):
                v = ((value - low) / (high - low + 1e-6)).clamp(0, 1)[None, None]
                tiles.append(F.interpolate(v, size=(S, S), mode="nearest")[0].expand(3, S, S))
        rows.append(torch.cat(tiles, dim=2))
    return torch.cat(rows, dim=1)


__all__ = ["DistillHead", "GeometryHead", "distill_loss", "geometry_loss", "prediction_grid"]
