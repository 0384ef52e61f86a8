"""Stage 2 for one backbone: pooled features of the hazard set (cached), feature files, the LOSO protocol.

``gaft test --config configs/probe/<method>.yaml`` ends here (:func:`evaluate`), ``gaft predict`` with
the same config too (:func:`extract_features`):

1. the feature cache is looked up for every requested pooling; when all are there, no image is read and
   the backbone does not run;
2. otherwise the trainer's test/predict loop runs :class:`gaft.modules.extractor.HazardFeatureExtractor`
   (one backbone forward per batch, every pooling from the same tokens, gathered from every process),
   and rank 0 stores every pooling in the cache;
3. rank 0 writes ``OUT/features_<pooling>.npz`` and, for an evaluation, runs
   :func:`gaft.evaluation.protocol.run_protocol` on the primary (first) pooling, writing ``results.csv``
   and ``summary.json`` into ``model.out_dir``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import lightning.pytorch as pl

from gaft.evaluation.cache import FeatureCache, cache_key
from gaft.evaluation.features import FeatureTable, save_features
from gaft.evaluation.protocol import check_folder, run_protocol
from gaft.io import file_sha256
from gaft.modules.extractor import HazardFeatureExtractor


@dataclass
class ExtractedFeatures:
    """Feature tables of one backbone, by pooling, and where they came from."""

    tables: dict[str, FeatureTable]
    from_cache: bool
    keys: dict[str, str] = field(default_factory=dict)  # pooling → cache key
    images_forwarded: int = 0


def cache_records(extractor: HazardFeatureExtractor, datamodule) -> dict[str, tuple[str, dict[str, Any]]]:
    """{pooling: (cache key, record)} of this backbone, adapter and hazard set."""
    adapter = {"sha256": file_sha256(extractor.adapter_file), "file": Path(extractor.adapter_file).name} \
        if extractor.adapter_file else "none"
    base = {"backbone": extractor.backbone_record(), "adapter": adapter, "data": datamodule.cache_settings()}
    return {p: (cache_key({**base, "pooling": p}), {**base, "pooling": p}) for p in extractor.poolings}


def _meta(extractor: HazardFeatureExtractor, pooling: str, key: str) -> dict[str, Any]:
    return {
        "method": extractor.method,
        "run": extractor.run_index,
        "pooling": pooling,
        "adapter_params": extractor.adapter_params,
        "adapter_file": Path(extractor.adapter_file).name if extractor.adapter_file else None,
        "backbone": extractor.backbone_config.name,
        "cache_key": key,
    }


def extract_features(trainer: pl.Trainer, extractor: HazardFeatureExtractor, datamodule, loop: str = "predict",
                     ckpt_path: str | None = None) -> ExtractedFeatures:
    """Feature tables of every requested pooling, from the cache or by running ``loop`` (``test``/``predict``).

    Every rank returns the tables; only rank 0 writes (cache entries and ``OUT/features_<pooling>.npz``).
    """
    extractor.check_datamodule(datamodule)
    datamodule.setup(loop)
    records = cache_records(extractor, datamodule)
    rows = datamodule.rows
    cache = FeatureCache(extractor.cache_dir) if extractor.cache_dir is not None else None
    cached: dict[str, FeatureTable] = {}
    if cache is not None:  # every rank reads the same files, so all agree without a collective
        for p, (key, _) in records.items():
            table = cache.get(key, frame_id=rows.frame_id)
            if table is None:
                break
            cached[p] = table
    from_cache = len(cached) == len(extractor.poolings)
    images = 0
    if from_cache:
        tables = cached
    else:
        run = trainer.test if loop == "test" else trainer.predict
        kwargs = {"verbose": False} if loop == "test" else {"return_predictions": False}
        run(extractor, datamodule=datamodule, ckpt_path=ckpt_path, **kwargs)
        features = extractor.take_features()
        images = extractor.images_forwarded
        tables = {}
        for p in extractor.poolings:
            key, record = records[p]
            tables[p] = FeatureTable(
                features=features[p], label=rows.label, scenario=rows.scenario, source=rows.source,
                is_augmented=rows.is_augmented, frame_id=rows.frame_id, sequence=rows.sequence,
                meta={"pooling": p, "cache_key": key}, origin=f"features of {extractor.method} ({p})",
            )
            if cache is not None and trainer.is_global_zero:
                cache.put(key, tables[p], record)
    for p, table in tables.items():
        table.meta = _meta(extractor, p, records[p][0])
    if trainer.is_global_zero:
        extractor.out_dir.mkdir(parents=True, exist_ok=True)
        for p, table in tables.items():
            save_features(extractor.out_dir / f"features_{p}.npz", table)
    trainer.strategy.barrier()
    return ExtractedFeatures(tables, from_cache, {p: k for p, (k, _) in records.items()}, images)


def evaluate(trainer: pl.Trainer, extractor: HazardFeatureExtractor, datamodule,
             ckpt_path: str | None = None) -> dict[str, Any] | None:
    """Features (see :func:`extract_features`) and the repeated-LOSO protocol on the primary pooling.

    Returns the summary on rank 0 (``None`` on the other ranks, which only help extracting).
    """
    check_folder(extractor.out_dir, extractor.protocol, extractor.method, extractor.run_index)
    extracted = extract_features(trainer, extractor, datamodule, loop="test", ckpt_path=ckpt_path)
    summary = None
    if trainer.is_global_zero:
        pooling = extractor.primary_pooling
        table = extracted.tables[pooling]
        meta = {
            "method": extractor.method,
            "run": extractor.run_index,
            "adapter_params": extractor.adapter_params,
            "features_file": f"features_{pooling}.npz",
            "feature_cache": {"hit": extracted.from_cache, "key": extracted.keys[pooling],
                              "images_forwarded": extracted.images_forwarded},
            "backbone": {"name": extractor.backbone_config.name, "weights_sha256": extractor.weights_sha256},
            "adapter_file": extractor.adapter_file,
            **extractor.ablation,
        }
        summary = run_protocol(table, extractor.out_dir, extractor.protocol, meta)
        metrics = {f"loso/{k}": v["mean"] for k, v in summary["metrics"].items() if v["mean"] is not None}
        if metrics and trainer.logger is not None:
            trainer.logger.log_metrics(metrics)
            trainer.logger.save()
    trainer.strategy.barrier()
    return summary
