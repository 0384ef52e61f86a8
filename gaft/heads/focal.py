"""Binary focal loss on logits (Lin et al. 2017), α for positives, as the Stage-2 probe uses it (docs/method.md §9).

ℓ = −α_t (1 − p_t)^γ log p_t with p_t = σ(s·z), s = +1 for positives and −1 for negatives,
α_t = α for positives and 1 − α for negatives. Written with log-sigmoid so that large |z| neither
overflows nor loses the gradient.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def _signed(logits: torch.Tensor, targets: torch.Tensor, alpha: float) -> tuple[torch.Tensor, torch.Tensor]:
    positive = targets.to(torch.bool)
    u = torch.where(positive, logits, -logits)  # s·z: log p_t = logsigmoid(u)
    alpha_t = torch.where(positive, torch.full_like(logits, alpha), torch.full_like(logits, 1.0 - alpha))
    return u, alpha_t


def focal_loss(
    logits: torch.Tensor,
    targets: torch.Tensor,
    alpha: float = 0.75,
    gamma: float = 2.0,
    weight: torch.Tensor | None = None,
    reduction: str = "mean",
) -> torch.Tensor:
    """Binary focal loss.

    Args:
        logits: [...] raw scores z.
        targets: [...] 0/1 (or bool) labels.
        alpha: weight of the positive class (1 − alpha for negatives).
        gamma: focusing exponent.
        weight: optional [...] per-sample weights; a 0/1 mask selects samples.
        reduction: ``mean`` (Σ wℓ / Σ w, i.e. the mean over masked samples), ``sum`` or ``none``.
    """
    u, alpha_t = _signed(logits, targets, alpha)
    loss = -alpha_t * torch.sigmoid(-u).pow(gamma) * F.logsigmoid(u)
    if weight is not None:
        loss = loss * weight.to(loss.dtype)
    if reduction == "none":
        return loss
    if reduction == "sum":
        return loss.sum()
    if reduction == "mean":
        total = weight.to(loss.dtype).sum() if weight is not None else torch.tensor(float(loss.numel()))
        return loss.sum() / total.clamp_min(torch.finfo(loss.dtype).tiny)
    raise ValueError(f"unknown reduction {reduction!r}; expected 'mean', 'sum' or 'none'")


def focal_loss_grad(
    logits: torch.Tensor, targets: torch.Tensor, alpha: float = 0.75, gamma: float = 2.0
) -> torch.Tensor:
    """dℓ/dz of the per-sample focal loss, elementwise (no reduction, no weights).

    With u = s·z, p = σ(u), q = σ(−u): dℓ/du = α_t q^γ (γ p log p − q), and dℓ/dz = s·dℓ/du. The batched
    probe uses this closed form instead of autograd; tests check it against autograd of :func:`focal_loss`.
    """
    u, alpha_t = _signed(logits, targets, alpha)
    p, q = torch.sigmoid(u), torch.sigmoid(-u)
    du = alpha_t * q.pow(gamma) * (gamma * p * F.logsigmoid(u) - q)
    return torch.where(targets.to(torch.bool), du, -du)
