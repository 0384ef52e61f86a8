"""Pooling of final-normed ViT tokens into one feature per image (docs/method.md §9).

``rollout`` is GAFT's feature, h = Σ_p (a_p / Σ_q a_q) t_p with the raw CLS-to-patch rollout weights
a; ``mean`` and ``cls`` are the pooling controls of Table 3.
"""

from __future__ import annotations

import torch

POOLING_MODES = ("rollout", "mean", "cls")


def pool_features(
    cls: torch.Tensor,
    patches: torch.Tensor,
    rollout_weights: torch.Tensor | None = None,
    mode: str = "rollout",
    eps: float = 1e-12,
) -> torch.Tensor:
    """Pool tokens into one vector per image.

    Args:
        cls: [B, D] final-normed CLS token.
        patches: [B, P, D] final-normed patch tokens.
        rollout_weights: [B, P] raw rollout weights a (non-negative); required for ``rollout``.
        mode: ``rollout``, ``mean`` or ``cls``.
        eps: floor of Σ a, so an all-zero rollout row gives a zero feature instead of NaN.

    Returns:
        [B, D] features.
    """
    if mode not in POOLING_MODES:
        raise ValueError(f"unknown pooling mode {mode!r}; expected one of {', '.join(POOLING_MODES)}")
    if patches.ndim != 3 or cls.ndim != 2 or cls.shape[0] != patches.shape[0] or cls.shape[1] != patches.shape[2]:
        raise ValueError(
            f"expected cls [B, D] and patches [B, P, D], got {tuple(cls.shape)} and {tuple(patches.shape)}"
        )
    if mode == "cls":
        return cls
    if mode == "mean":
        return patches.mean(dim=1)
    if rollout_weights is None:
        raise ValueError("pooling mode 'rollout' needs rollout_weights [B, P]")
    if rollout_weights.shape != patches.shape[:2]:
        raise ValueError(
            f"rollout_weights must be [B, P] = {tuple(patches.shape[:2])}, got {tuple(rollout_weights.shape)}"
        )
    a = rollout_weights.to(patches.dtype)
    w = a / a.sum(dim=1, keepdim=True).clamp_min(eps)  # [B, P], rows sum to 1
    return torch.einsum("bp,bpd->bd", w, patches)
