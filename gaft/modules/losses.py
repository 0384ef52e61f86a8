"""Stage 1 objective (paper Eqs. 3-5, docs/method.md §8) and its learning-rate schedule, as pure functions.

Nothing here knows Lightning, so the maths is testable on hand-made tensors:

- :func:`geo_loss`: L_geo = Σ W_valid·(R − M*)² / Σ W_valid per image (:func:`geo_error`), mean over images
  with Σ W_valid > 0;
- :func:`kl_loss`: L_KL = KL(softmax(z_frozen) ‖ softmax(z_adapt)) over the CLS features
  (:func:`kl_divergence`), batch mean;
- :func:`stage1_loss`: L = L_geo + β_kl·L_KL, the one place the two terms are combined (training and the
  Stage 1 evidence);
- :func:`rollout_correlation`: Pearson correlation of R and M* over each image's valid pixels, the Stage 1
  evidence that R moved onto M* (not a training loss);
- :func:`warmup_cosine`: the factor on the base learning rate (linear warm-up, then cosine decay).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor


def _check_maps(name: str, rollout: Tensor, prior: Tensor, valid: Tensor) -> None:
    if not rollout.shape == prior.shape == valid.shape or rollout.ndim != 3:
        raise ValueError(
            f"{name} needs rollout, prior and valid of one shape [B, H, W]; got {tuple(rollout.shape)}, "
            f"{tuple(prior.shape)} and {tuple(valid.shape)}"
        )


def geo_error(rollout: Tensor, prior: Tensor, valid: Tensor) -> tuple[Tensor, Tensor]:
    """Eq. 4 per image: ``(error [B] float32, used [B] bool)``; ``used`` is Σ W_valid > 0 (else error 0)."""
    _check_maps("geo_error", rollout, prior, valid)
    rollout, prior, valid = rollout.float(), prior.float(), valid.float()
    weight = valid.sum(dim=(1, 2))  # [B]
    per_image = (valid * (rollout - prior) ** 2).sum(dim=(1, 2)) / weight.clamp_min(1e-12)  # [B]
    used = weight > 0
    return torch.where(used, per_image, torch.zeros_like(per_image)), used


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
    _check_maps("geo_loss", rollout, prior, valid)
    per_image, used = geo_error(rollout, prior, valid)
    count = used.sum()
    return per_image.sum() / count.clamp_min(1), count


def stage1_loss(loss_geo, loss_kl, beta_kl: float):
    """Eq. 3: L = L_geo + β_kl·L_KL (tensors in training, floats in the Stage 1 evidence)."""
    return loss_geo + beta_kl * loss_kl


def kl_loss(z_frozen: Tensor, z_adapt: Tensor, mask: Tensor | None = None) -> Tensor:
    """KL(softmax(z_frozen) ‖ softmax(z_adapt)), softmax over the feature axis, mean over the batch.

    Args:
        z_frozen: final-normed CLS tokens of the frozen reference ``[B, D]`` (no gradient expected).
        z_adapt: the same for the adapted model ``[B, D]``.
        mask: optional ``[B]`` bool; images with ``False`` are left out of the mean (0 when none is left).
    """
    per_image = kl_divergence(z_frozen, z_adapt)  # [B]
    if mask is None:
        return per_image.mean()
    mask = mask.to(per_image.device, torch.bool)
    return torch.where(mask, per_image, torch.zeros_like(per_image)).sum() / mask.sum().clamp_min(1)


def kl_divergence(z_frozen: Tensor, z_adapt: Tensor) -> Tensor:
    """Eq. 5 per image: KL(softmax(z_frozen) ‖ softmax(z_adapt)) ``[B]`` float32 of two ``[B, D]`` tensors."""
    if z_frozen.shape != z_adapt.shape or z_adapt.ndim != 2:
        raise ValueError(f"kl_loss needs two [B, D] tensors of one shape; got {tuple(z_frozen.shape)} and "
                         f"{tuple(z_adapt.shape)}")
    log_p = F.log_softmax(z_frozen.float(), dim=-1)  # [B, D]
    log_q = F.log_softmax(z_adapt.float(), dim=-1)
    return (log_p.exp() * (log_p - log_q)).sum(dim=-1)


def rollout_correlation(rollout: Tensor, prior: Tensor, valid: Tensor, eps: float = 1e-12) -> tuple[Tensor, Tensor]:
    """Pearson correlation of R and M* per image over its valid pixels, weighted by W_valid.

    Args:
        rollout: R ``[B, H, W]``.
        prior: M* ``[B, H, W]``.
        valid: W_valid ``[B, H, W]`` (0/1 or weights); pixels of weight 0 do not count.

    Returns:
        ``(r [B] float32, defined [B] bool)``. ``r`` is NaN where it is undefined: no valid pixel, or R or
        M* constant over the valid pixels (a failed prior, an M* that is 0 everywhere).
    """
    _check_maps("rollout_correlation", rollout, prior, valid)
    x, y, w = rollout.double(), prior.double(), valid.double()  # float64: sums over 50k pixels
    total = w.sum(dim=(1, 2))  # [B]
    safe = total.clamp_min(eps)
    dx = x - ((w * x).sum(dim=(1, 2)) / safe)[:, None, None]
    dy = y - ((w * y).sum(dim=(1, 2)) / safe)[:, None, None]
    cov = (w * dx * dy).sum(dim=(1, 2))
    var_x, var_y = (w * dx * dx).sum(dim=(1, 2)), (w * dy * dy).sum(dim=(1, 2))
    scale = total.clamp_min(eps) * eps  # variances this small are rounding of a constant map
    defined = (total > 0) & (var_x > scale) & (var_y > scale)
    r = cov / (var_x * var_y).clamp_min(eps * eps).sqrt()
    r = torch.where(defined, r.clamp(-1.0, 1.0), torch.full_like(r, math.nan))
    return r.float(), defined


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


def adamw_warmup_cosine(params, total_steps: int, *, lr: float, weight_decay: float, betas: tuple[float, float],
                        warmup_frac: float, min_lr_frac: float) -> dict:
    """``configure_optimizers``' answer for Stage 1 and pretraining: AdamW with :func:`warmup_cosine` per step.

    ``total_steps`` is the trainer's estimate of optimiser steps (at least 1); the warm-up is ``warmup_frac`` of it.
    """
    from functools import partial

    from torch.optim.lr_scheduler import LambdaLR

    optimizer = torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay, betas=betas)
    total = max(1, int(total_steps))
    schedule = partial(warmup_cosine, total_steps=total, warmup_steps=min(total, round(warmup_frac * total)),
                       min_factor=min_lr_frac)
    return {"optimizer": optimizer,
            "lr_scheduler": {"scheduler": LambdaLR(optimizer, schedule), "interval": "step", "frequency": 1}}
