"""Stage 1 objective (paper Eqs. 3-5, docs/method.md §8) and its learning-rate schedule, as pure functions.

Nothing here knows Lightning, so the maths is testable on hand-made tensors:

- :func:`geo_loss`: L_geo = Σ W_valid·(R − M*)² / Σ W_valid per image, mean over images with Σ W_valid > 0;
- :func:`kl_loss`: L_KL = KL(softmax(z_frozen) ‖ softmax(z_adapt)) over the CLS features, batch mean;
- :func:`warmup_cosine`: the factor on the base learning rate (linear warm-up, then cosine decay).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor


def geo_loss(rollout: Tensor, prior: Tensor, valid: Tensor) -> tuple[Tensor, Tensor]:
    """Masked mean-squared error between the rollout map R and the prior M*.

    Args:
        rollout: R ``[B, H, W]`` in [0, 1] (upsampled rollout).
        prior: M* ``[B, H, W]``.
        valid: W_valid ``[B, H, W]`` (0/1 or weights); an image whose weights sum to 0 is left out.

    Returns:
        ``(loss, used)``: the scalar loss (float32) and the number of images that entered the mean.
        With no usable image the loss is an exact 0 that is still connected to ``rollout``'s graph,
        so a backward pass (and DDP's gradient all-reduce) runs as on any other batch.
    """
    if not rollout.shape == prior.shape == valid.shape or rollout.ndim != 3:
        raise ValueError(
            f"geo_loss needs rollout, prior and valid of one shape [B, H, W]; got {tuple(rollout.shape)}, "
            f"{tuple(prior.shape)} and {tuple(valid.shape)}"
        )
    rollout, prior, valid = rollout.float(), prior.float(), valid.float()
    weight = valid.sum(dim=(1, 2))  # [B]
    per_image = (valid * (rollout - prior) ** 2).sum(dim=(1, 2)) / weight.clamp_min(1e-12)  # [B]
    used = weight > 0
    count = used.sum()
    loss = torch.where(used, per_image, torch.zeros_like(per_image)).sum() / count.clamp_min(1)
    return loss, count


def kl_loss(z_frozen: Tensor, z_adapt: Tensor, mask: Tensor | None = None) -> Tensor:
    """KL(softmax(z_frozen) ‖ softmax(z_adapt)), softmax over the feature axis, mean over the batch.

    Args:
        z_frozen: final-normed CLS tokens of the frozen reference ``[B, D]`` (no gradient expected).
        z_adapt: the same for the adapted model ``[B, D]``.
        mask: optional ``[B]`` bool; images with ``False`` are left out of the mean (0 when none is left).
    """
    if z_frozen.shape != z_adapt.shape or z_adapt.ndim != 2:
        raise ValueError(f"kl_loss needs two [B, D] tensors of one shape; got {tuple(z_frozen.shape)} and "
                         f"{tuple(z_adapt.shape)}")
    log_p = F.log_softmax(z_frozen.float(), dim=-1)  # [B, D]
    log_q = F.log_softmax(z_adapt.float(), dim=-1)
    per_image = (log_p.exp() * (log_p - log_q)).sum(dim=-1)  # [B]
    if mask is None:
        return per_image.mean()
    mask = mask.to(per_image.device, torch.bool)
    return torch.where(mask, per_image, torch.zeros_like(per_image)).sum() / mask.sum().clamp_min(1)


def warmup_cosine(step: int, total_steps: int, warmup_steps: int, min_factor: float = 0.0) -> float:
    """Factor on the base learning rate at optimiser step ``step`` (0-based).

    Linear warm-up from 1/warmup_steps to 1 over the first ``warmup_steps`` steps, then a half cosine
    from 1 down to ``min_factor`` at ``total_steps``; constant ``min_factor`` beyond.
    """
    if total_steps < 1:
        raise ValueError(f"total_steps must be >= 1, got {total_steps}")
    if not 0 <= warmup_steps <= total_steps:
        raise ValueError(f"warmup_steps must be in [0, total_steps={total_steps}], got {warmup_steps}")
    if step < warmup_steps:
        return (step + 1) / warmup_steps
    decay_steps = total_steps - warmup_steps
    if decay_steps <= 0:
        return 1.0
    progress = min(1.0, (step - warmup_steps) / decay_steps)
    return min_factor + (1.0 - min_factor) * 0.5 * (1.0 + math.cos(math.pi * progress))
