"""``gaft probe fit``: the deployable probe of one backbone (+ adapter) on a whole hazard set.

1. Features of every row (originals and the fixed variants of positives) for the extractor's poolings,
   from the feature cache or by one predict loop (:func:`gaft.pipelines.hazard.extract_features`, the
   same entries ``gaft test`` uses); ``OUT/features_<pooling>.npz`` are written beside the probe.
2. :func:`gaft.evaluation.deploy_probe.fit_deployable_probe` on the primary pooling with the protocol's
   probe settings and the threshold rule (``cv``, ``false_alarms`` or ``loso``).
3. ``OUT/probe.safetensors`` + ``OUT/probe.json`` (:func:`gaft.evaluation.deploy_probe.save_probe`) with the
   folded probe, the threshold, the rule and the estimate behind it, the pooling and the preprocessing, and
   the provenance: the backbone record (preset, weights file name and sha256, architecture), the adapter
   file's sha256 and config, the hazard manifest's fingerprint with the augmentation settings, the gaft
   version and the date.

The deployable probe itself (fit, record, files) lives in :mod:`gaft.evaluation.deploy_probe`; this
module only wires the feature extraction to it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import lightning.pytorch as pl

from gaft.adapters.io import backbone_record
from gaft.deploy.provenance import adapter_provenance, now, require_adapter_json
from gaft.evaluation.deploy_probe import (
    DEFAULT_RULE,
    DeployableProbe,
    ProbeFileError,
    fit_deployable_probe,
    probe_record,
    save_probe,
)
from gaft.modules.extractor import HazardFeatureExtractor
from gaft.pipelines.hazard import extract_features
from gaft.version import __version__


@dataclass
class ProbeFitResult:
    out: Path
    probe: DeployableProbe
    record: dict[str, Any]
    from_cache: bool


def origin(extractor: HazardFeatureExtractor, datamodule, table) -> dict[str, Any]:
    """What ``probe.json`` records about the extraction: training settings, preprocessing and provenance."""
    protocol, settings = extractor.evaluation.protocol, datamodule.cache_settings()
    return {
        "method": extractor.evaluation.method,
        "pooling": extractor.primary_pooling,
        "training": {
            "probe": protocol.probe.to_dict(),
            "protocol": {"seed": int(protocol.seed), "folds": int(protocol.folds), "beta": float(protocol.beta),
                         "normal_split_by": protocol.normal_split_by},
            "counts": table.counts(),
            "rows": len(table),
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


def run_probe_fit(trainer: pl.Trainer, extractor: HazardFeatureExtractor, datamodule, out: str | Path,
                  threshold_by: str = DEFAULT_RULE, false_alarms_per_1k: float | None = None,
                  alarm: str = "1/1", allow_adapter_without_json: bool = False) -> ProbeFitResult | None:
    """Features (cached), the deployable probe and its files in ``out``; what was written (rank 0, else ``None``).

    ``allow_adapter_without_json``: accept an adapter file whose ``.json`` record is missing (its header's copy).
    """
    require_adapter_json(extractor.adapter_file, allow_adapter_without_json, ProbeFileError)
    out = Path(out)
    if out.exists() and not out.is_dir():  # before the feature extraction, not after it
        raise ProbeFileError(f"--out {out}: is a file, not a folder")
    if threshold_by == "false_alarms" and false_alarms_per_1k is None:
        raise ProbeFileError("--threshold_by false_alarms needs --false_alarms_per_1k X (alarm onsets per 1,000 "
                             "normal frames the robot may show)")
    extracted = extract_features(trainer, extractor, datamodule, loop="predict", out_dir=out)  # beside the probe
    if not trainer.is_global_zero:
        return None
    table = extracted.tables[extractor.primary_pooling]
    fitted = fit_deployable_probe(table, extractor.evaluation.protocol, threshold_by, false_alarms_per_1k, alarm)
    record = probe_record(fitted, **origin(extractor, datamodule, table))
    save_probe(out, fitted, record)
    return ProbeFitResult(out=out, probe=fitted, record=fitted.record, from_cache=extracted.from_cache)
