"""Stage-2 heads: token pooling, focal loss and the affine hazard probe (sequential and batched)."""

from gaft.heads.focal import focal_loss, focal_loss_grad
from gaft.heads.pooling import POOLING_MODES, pool_features
from gaft.heads.probe import AffineProbe, Probe, ProbeBatch, ProbeConfig, fit_probe, fit_probes, fit_probes_sequential

__all__ = [
    "POOLING_MODES",
    "AffineProbe",
    "Probe",
    "ProbeBatch",
    "ProbeConfig",
    "fit_probe",
    "fit_probes",
    "fit_probes_sequential",
    "focal_loss",
    "focal_loss_grad",
    "pool_features",
]
