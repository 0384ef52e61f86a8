"""``gaft probe fit``: the deployable probe of one backbone (+ adapter) on a whole hazard set.

1. Features of every row (originals and the fixed variants of positives) for the extractor's poolings,
   from the feature cache or by one predict loop (:func:`gaft.pipelines.hazard.extract_features`, the
   same entries ``gaft test`` uses); ``OUT/features_<pooling>.npz`` are written beside the probe.
2. :func:`gaft.evaluation.deploy_probe.fit_deployable_probe` on the primary pooling with the protocol's
   probe settings and the threshold rule ``threshold_by`` (``loso`` or ``cv``).
3. ``OUT/probe.safetensors`` + ``OUT/probe.json`` (:mod:`gaft.deploy.probe_file`) with the folded probe,
   the threshold and the estimate behind it, the pooling and the preprocessing, and the provenance: the
   backbone record (preset, weights file name and sha256, architecture), the adapter file's sha256 and
   config, the hazard manifest's fingerprint with the augmentation settings, the gaft version and the date.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import lightning.pytorch as pl

from gaft.adapters.io import backbone_record
from gaft.deploy.probe_file import save_probe
from gaft.deploy.provenance import adapter_provenance, now
from gaft.evaluation.deploy_probe import DeployableProbe, fit_deployable_probe
from gaft.modules.extractor import HazardFeatureExtractor
from gaft.pipelines.hazard import extract_features
from gaft.version import __version__


@dataclass
class ProbeFitResult:
    out: Path
    probe: DeployableProbe
    record: dict[str, Any]
    from_cache: bool


def probe_record(extractor: HazardFeatureExtractor, datamodule, fitted: DeployableProbe, rows: int,
                 counts: dict[str, Any]) -> dict[str, Any]:
    """``probe.json`` (without format and version) of a probe fitted on ``extractor``'s features."""
    protocol = extractor.protocol
    settings = datamodule.cache_settings()
    return {
        "method": extractor.method,
        "pooling": extractor.primary_pooling,
        "dim": fitted.dim,
        "threshold": fitted.threshold,
        "threshold_by": fitted.threshold_by,
        "estimate": fitted.estimate,
        "training": {
            "probe": protocol.probe.to_dict(),
            "protocol": {"seed": int(protocol.seed), "folds": int(protocol.folds), "beta": float(protocol.beta),
                         "normal_split_by": protocol.normal_split_by},
            "counts": counts,
            "rows": int(rows),
        },
        "preprocess": dict(settings["preprocess"]),
        "provenance": {
            "backbone": backbone_record(extractor.backbone_config, extractor.weights_sha256),
            "adapter": adapter_provenance(extractor.adapter_file),
            "hazard": {"root": str(datamodule.root), "manifest_sha256": settings["manifest"],
                       "augment": settings["augment"]},
            "gaft_version": __version__,
            "date": now(),
        },
    }


def fit_probe(trainer: pl.Trainer, extractor: HazardFeatureExtractor, datamodule, out: str | Path,
              threshold_by: str = "loso") -> ProbeFitResult | None:
    """Features (cached), the deployable probe and its files in ``out``; what was written (rank 0, else ``None``)."""
    out = Path(out)
    extractor.out_dir = out  # the feature files go beside the probe
    extracted = extract_features(trainer, extractor, datamodule, loop="predict")
    if not trainer.is_global_zero:
        return None
    table = extracted.tables[extractor.primary_pooling]
    protocol = extractor.protocol
    fitted = fit_deployable_probe(table, protocol, threshold_by)
    record = probe_record(extractor, datamodule, fitted, len(table), table.counts())
    p = fitted.probe
    save_probe(out, fitted.weight, fitted.bias, record, mean=p.mean.numpy(), std=p.std.numpy())
    return ProbeFitResult(out=out, probe=fitted, record=record, from_cache=extracted.from_cache)
