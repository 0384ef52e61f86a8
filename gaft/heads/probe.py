"""The Stage-2 hazard probe (docs/method.md §9): standardisation + affine D → 1, focal loss, full-batch AdamW.

Two implementations of one algorithm:

- :func:`fit_probe` trains one probe with autograd and ``torch.optim.AdamW``. It is plain and slow and
  serves as the test oracle.
- :func:`fit_probes` trains M probes that share the rows of one feature matrix X [N, D] and differ in
  their training rows (``train_mask`` [M, N]) as one tensor program: the inner-CV and outer probes of
  every direction of a chunk of LOSO repetitions.

The batched version never standardises X per probe (an [M, N, D] tensor). With μ, σ the probe's
training mean/std, the logit ((x − μ)/σ)·w + b equals x·(w/σ) + (b − μ·(w/σ)), so each step is one
[N, D] × [D, M] product for the logits and one [M, N] × [N, D] product for the gradient; the chain rule
through the folded standardisation gives ∂L/∂w = (Xᵀr − μ Σr)/σ and ∂L/∂b = Σr for r = ∂L/∂z. AdamW
is elementwise, so the hand-written update on [M, D] is exactly M independent ``torch.optim.AdamW``
runs.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import Tensor, nn

from gaft.heads.focal import focal_loss

ArrayLike = np.ndarray | torch.Tensor | Sequence


@dataclass(frozen=True)
class ProbeConfig:
    """Probe training settings (defaults: docs/method.md §9). ``weight_decay`` applies to the weights, not the bias."""

    lr: float = 1e-2
    steps: int = 300
    weight_decay: float = 0.0
    beta1: float = 0.9
    beta2: float = 0.999
    eps: float = 1e-8
    alpha: float = 0.75  # focal-loss weight of positives
    gamma: float = 2.0  # focal-loss focusing exponent
    std_min: float = 1e-6  # floor of the per-feature std, so constant features do not divide by zero
    dtype: str = "float32"

    def __post_init__(self) -> None:
        if self.dtype not in ("float32", "float64"):
            raise ValueError(f"ProbeConfig.dtype must be 'float32' or 'float64', got {self.dtype!r}")
        for key in ("lr", "weight_decay", "beta1", "beta2", "eps", "alpha", "gamma", "std_min"):
            if not math.isfinite(getattr(self, key)):
                raise ValueError(f"probe.{key} must be a finite number, got {getattr(self, key)}")
        if self.steps < 0 or self.lr <= 0 or self.std_min <= 0:
            raise ValueError(f"ProbeConfig needs steps >= 0, lr > 0, std_min > 0; got {self}")
        if not 0.0 <= self.alpha <= 1.0:
            raise ValueError(f"ProbeConfig.alpha must lie in [0, 1], got {self.alpha}")

    @property
    def torch_dtype(self) -> torch.dtype:
        return getattr(torch, self.dtype)

    def to_dict(self) -> dict:
        return asdict(self)


# single probe: the oracle -------------------------------------------------------------------------


@dataclass
class Probe:
    """One fitted probe: logit(x) = ((x − mean) / std) · weight + bias."""

    mean: torch.Tensor  # [D]
    std: torch.Tensor  # [D]
    weight: torch.Tensor  # [D]
    bias: torch.Tensor  # [] scalar

    def scores(self, X: ArrayLike) -> torch.Tensor:
        """Logits of the rows of X [N, D] → [N]."""
        X = torch.as_tensor(np.asarray(X) if not isinstance(X, torch.Tensor) else X, dtype=self.mean.dtype)
        return ((X - self.mean) / self.std) @ self.weight + self.bias


def fit_probe(
    X: ArrayLike, y: ArrayLike, config: ProbeConfig = ProbeConfig(), weight: ArrayLike | None = None
) -> Probe:
    """Train one probe on the rows of X [N, D] with labels y [N] (rows with weight 0 are left out).

    Standardisation uses the (weighted) mean and population std of the training rows.
    """
    dtype = config.torch_dtype
    X = torch.as_tensor(np.asarray(X), dtype=dtype)
    y = torch.as_tensor(np.asarray(y)).to(torch.bool)
    w = torch.ones(X.shape[0], dtype=dtype) if weight is None else torch.as_tensor(np.asarray(weight), dtype=dtype)
    keep = w > 0
    if not keep.any():
        raise ValueError("fit_probe: no training rows (every weight is 0)")
    X, y, w = X[keep], y[keep], w[keep]
    total = w.sum()
    mean = (w[:, None] * X).sum(0) / total
    std = ((w[:, None] * (X - mean).square()).sum(0) / total).sqrt().clamp_min(config.std_min)
    Xs = (X - mean) / std  # [n, D]

    coef = torch.zeros(X.shape[1], dtype=dtype, requires_grad=True)
    bias = torch.zeros((), dtype=dtype, requires_grad=True)
    optimizer = torch.optim.AdamW(
        [{"params": [coef], "weight_decay": config.weight_decay}, {"params": [bias], "weight_decay": 0.0}],
        lr=config.lr,
        betas=(config.beta1, config.beta2),
        eps=config.eps,
        foreach=False,
    )
    for _ in range(config.steps):
        optimizer.zero_grad(set_to_none=True)
        loss = focal_loss(Xs @ coef + bias, y, config.alpha, config.gamma, weight=w)
        loss.backward()
        optimizer.step()
    return Probe(mean=mean, std=std, weight=coef.detach(), bias=bias.detach())


# many probes at once ------------------------------------------------------------------------------


@dataclass
class ProbeBatch:
    """M fitted probes; probe m: logit(x) = ((x − mean[m]) / std[m]) · weight[m] + bias[m]."""

    mean: torch.Tensor  # [M, D]
    std: torch.Tensor  # [M, D]
    weight: torch.Tensor  # [M, D]
    bias: torch.Tensor  # [M]

    def __len__(self) -> int:
        return int(self.bias.shape[0])

    def probe(self, m: int) -> Probe:
        return Probe(mean=self.mean[m], std=self.std[m], weight=self.weight[m], bias=self.bias[m])

    def scores(self, X: ArrayLike) -> torch.Tensor:
        """Logits of every probe on every row of X [N, D] → [M, N], as one matrix product."""
        X = torch.as_tensor(np.asarray(X) if not isinstance(X, torch.Tensor) else X, dtype=self.mean.dtype)
        X = X.to(self.mean.device)
        center = self.mean.mean(0)  # [D]; centring first keeps the folded bias free of cancellation
        V = self.weight / self.std  # [M, D]
        c = self.bias - ((self.mean - center) * V).sum(1)  # [M]
        return torch.addmm(c, X - center, V.T).T

    @classmethod
    def stack(cls, probes: Sequence[Probe]) -> ProbeBatch:
        return cls(
            mean=torch.stack([p.mean for p in probes]),
            std=torch.stack([p.std for p in probes]),
            weight=torch.stack([p.weight for p in probes]),
            bias=torch.stack([p.bias.reshape(()) for p in probes]),
        )


def _as_mask(train_mask: ArrayLike, n: int) -> torch.Tensor:
    W = torch.as_tensor(np.asarray(train_mask) if not isinstance(train_mask, torch.Tensor) else train_mask)
    if W.ndim != 2 or W.shape[1] != n:
        raise ValueError(f"train_mask must be [M, N] with N = {n} rows of X, got {tuple(W.shape)}")
    W = W.to(torch.float64)
    if (W < 0).any():
        raise ValueError("train_mask holds negative weights; expected a bool mask or non-negative weights")
    empty = torch.nonzero(W.sum(1) <= 0).flatten()
    if len(empty):
        raise ValueError(f"train_mask rows {empty[:10].tolist()} select no training rows")
    return W


def fit_probes(
    X: ArrayLike,
    y: ArrayLike,
    train_mask: ArrayLike,
    config: ProbeConfig = ProbeConfig(),
    groups: ArrayLike | None = None,
    device: str | torch.device | None = None,
) -> ProbeBatch:
    """Train M probes on one feature matrix, each on its own rows, as one batched program.

    Args:
        X: [N, D] features.
        y: [N] 0/1 labels.
        train_mask: [M, N] bool mask (or non-negative sample weights) of each probe's training rows.
        config: training settings shared by all probes.
        groups: optional [M] ints. Probes of one group are trained on the rows of the union of their
            masks only, which saves the rows no probe of the group uses (in LOSO: the held-out
            scenario's positives and variants, grouped by direction). Results do not depend on it.
        device: where to train (default: CPU); the returned probes live there.

    Returns:
        The M fitted probes, identical (up to float rounding) to M calls of :func:`fit_probe`.
    """
    dtype = config.torch_dtype
    device = torch.device(device or "cpu")
    X64, yb, W, group = _batch_inputs(X, y, train_mask, groups, device)
    n, d = X64.shape
    m_total = W.shape[0]

    # Statistics in float64 on globally centred features: the one-pass variance E[x²] − μ² is then
    # accurate, and it is one [M, N] × [N, D] product instead of M passes.
    center = X64.mean(0)
    Xc64 = X64 - center
    count = W.sum(1, keepdim=True)  # [M, 1]
    mu_c64 = (W @ Xc64) / count  # [M, D], probe means relative to `center`
    var = ((W @ Xc64.square()) / count - mu_c64.square()).clamp_min(0.0)
    std = var.sqrt().clamp_min(config.std_min).to(dtype)  # [M, D]
    mu_c = mu_c64.to(dtype)
    inv_std = 1.0 / std

    # Contiguous groups turn per-step gathers into slices.
    order = torch.argsort(group, stable=True)
    sorted_group = group[order]
    bounds = torch.unique_consecutive(sorted_group, return_counts=True)[1].cumsum(0).tolist()
    blocks = _group_blocks(Xc64, yb, W, count, order, bounds, config.alpha, dtype)
    mu_c, std, inv_std = mu_c[order], std[order], inv_std[order]

    gamma = config.gamma
    tiny = torch.finfo(dtype).tiny
    weight = torch.zeros(m_total, d, dtype=dtype, device=device)
    bias = torch.zeros(m_total, dtype=dtype, device=device)
    m_w, v_w = torch.zeros_like(weight), torch.zeros_like(weight)
    m_b, v_b = torch.zeros_like(bias), torch.zeros_like(bias)
    grad_w, grad_b = torch.empty_like(weight), torch.empty_like(bias)
    for step in range(1, config.steps + 1):
        V = weight * inv_std  # [M, D]: standardisation folded into the weights
        VA = torch.cat([V, (bias - (mu_c * V).sum(1))[:, None]], 1)  # [M, D+1]: and the folded bias
        for sl, signed, coef in blocks:  # one iteration per group (LOSO: per direction), not per probe
            u = torch.mm(signed, VA[sl].T)  # [n_g, M_g] signed logits s·z
            p = torch.sigmoid(u)
            q = torch.rsub(p, 1.0)
            # q − γ p log p; log of the clamped p is cheaper than logsigmoid, and p log p → 0 where p underflows
            r = torch.addcmul(q, p, p.clamp_min(tiny).log_(), value=-gamma)
            r.mul_(q.pow_(gamma)).mul_(coef)  # [n_g, M_g] = s·∂L/∂z = ∂L/∂u per probe (zero off its rows)
            G = torch.mm(r.T, signed)  # [M_g, D+1]: Σ (∂L/∂z) x and, last, Σ ∂L/∂z
            grad_w[sl] = (G[:, :d] - mu_c[sl] * G[:, d:]) * inv_std[sl]
            grad_b[sl] = G[:, d]
        _adamw_(weight, grad_w, m_w, v_w, step, config, config.weight_decay)
        _adamw_(bias, grad_b, m_b, v_b, step, config, 0.0)

    unsort = torch.argsort(order)
    mean = (mu_c.to(torch.float64) + center).to(dtype)
    return ProbeBatch(mean=mean[unsort], std=std[unsort], weight=weight[unsort], bias=bias[unsort])


def _batch_inputs(X: ArrayLike, y: ArrayLike, train_mask: ArrayLike, groups: ArrayLike | None,
                  device: torch.device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The inputs of :func:`fit_probes` checked, on ``device``: X [N, D] float64, y [N] bool, W [M, N], groups [M]."""
    X64 = torch.as_tensor(np.asarray(X) if not isinstance(X, torch.Tensor) else X, dtype=torch.float64).to(device)
    if X64.ndim != 2:
        raise ValueError(f"X must be [N, D], got {tuple(X64.shape)}")
    n = X64.shape[0]
    yb = torch.as_tensor(np.asarray(y) if not isinstance(y, torch.Tensor) else y).to(device=device, dtype=torch.bool)
    if yb.shape != (n,):
        raise ValueError(f"y must be [N] = [{n}], got {tuple(yb.shape)}")
    W = _as_mask(train_mask, n).to(device)  # [M, N] float64
    m_total = W.shape[0]
    group = torch.zeros(m_total, dtype=torch.long) if groups is None else torch.as_tensor(np.asarray(groups))
    group = group.to(device)
    if group.shape != (m_total,):
        raise ValueError(f"groups must be [M] = [{m_total}], got {tuple(group.shape)}")
    return X64, yb, W, group


def _group_blocks(Xc64: torch.Tensor, yb: torch.Tensor, W: torch.Tensor, count: torch.Tensor, order: torch.Tensor,
                  bounds: list[int], alpha: float, dtype: torch.dtype) -> list[tuple[slice, Tensor, Tensor]]:
    """Per group of probes: (slice of the sorted probes, [s·X, s] [n_g, D+1], coef [n_g, M_g]).

    Rows carry their sign s (u = s·z) and a trailing column s, so that one product gives the signed logits
    u = [s·x, s]·[w/σ; c] and one product gives both Σ (∂L/∂z) x and Σ ∂L/∂z.
    """
    sign = torch.where(yb, 1.0, -1.0).to(torch.float64)  # [N]: u = s·z
    alpha_t = torch.where(yb, alpha, 1.0 - alpha).to(torch.float64)  # [N]
    blocks = []
    start = 0
    for stop in bounds:
        probes = order[start:stop]
        Wg = W[probes]  # [M_g, N]
        rows = torch.nonzero(Wg.sum(0) > 0).flatten()
        signed = torch.cat([Xc64[rows] * sign[rows, None], sign[rows, None]], 1).to(dtype)
        # coef: −α_t · mask / Σw (the minus undoes the sign of q − γ p log p in fit_probes)
        coef = -(Wg[:, rows] / count[probes]).T * alpha_t[rows, None]  # [n_g, M_g]
        blocks.append((slice(start, stop), signed, coef.to(dtype)))
        start = stop
    return blocks


def _adamw_(
    param: torch.Tensor, grad: torch.Tensor, m: torch.Tensor, v: torch.Tensor, step: int, cfg: ProbeConfig, wd: float
) -> None:
    """One AdamW step in place, in the order of ``torch.optim.AdamW`` (so results agree to rounding)."""
    if wd:
        param.mul_(1.0 - cfg.lr * wd)
    m.lerp_(grad, 1.0 - cfg.beta1)
    v.mul_(cfg.beta2).addcmul_(grad, grad, value=1.0 - cfg.beta2)
    step_size = cfg.lr / (1.0 - cfg.beta1**step)
    denom = (v.sqrt() / (1.0 - cfg.beta2**step) ** 0.5).add_(cfg.eps)
    param.addcdiv_(m, denom, value=-step_size)


def fit_probes_sequential(
    X: ArrayLike, y: ArrayLike, train_mask: ArrayLike, config: ProbeConfig = ProbeConfig(), groups=None
) -> ProbeBatch:
    """The oracle with the interface of :func:`fit_probes`: one :func:`fit_probe` per mask row."""
    X = np.asarray(X)
    W = _as_mask(train_mask, X.shape[0])
    return ProbeBatch.stack([fit_probe(X, y, config, weight=W[m].numpy()) for m in range(W.shape[0])])


# deployable module --------------------------------------------------------------------------------


class AffineProbe(nn.Module):
    """The probe as a module for deployment: standardise with stored statistics, then affine D → 1.

    Args:
        dim: feature width D.
        config: training settings used by :meth:`fit`.
    """

    def __init__(self, dim: int = 384, config: ProbeConfig | dict | None = None) -> None:
        super().__init__()
        self.config = ProbeConfig(**config) if isinstance(config, dict) else (config or ProbeConfig())
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))
        self.linear = nn.Linear(dim, 1)
        nn.init.zeros_(self.linear.weight)
        nn.init.zeros_(self.linear.bias)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """[B, D] features → [B] hazard logits."""
        return self.linear((features - self.mean) / self.std).squeeze(-1)

    @torch.no_grad()
    def load_probe(self, probe: Probe) -> AffineProbe:
        """Copy a fitted :class:`Probe` into this module."""
        self.mean.copy_(probe.mean)
        self.std.copy_(probe.std)
        self.linear.weight.copy_(probe.weight[None])
        self.linear.bias.copy_(probe.bias.reshape(1))
        return self

    def fit(self, X: ArrayLike, y: ArrayLike, weight: ArrayLike | None = None) -> AffineProbe:
        """Train on features X [N, D] and labels y [N] with :func:`fit_probe`."""
        return self.load_probe(fit_probe(X, y, self.config, weight=weight))
