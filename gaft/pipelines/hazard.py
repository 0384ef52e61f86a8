"""The Stage 2 runner: the run settings of one evaluation, the feature cache, the feature files, the LOSO protocol.

The anomalib split: :class:`gaft.modules.extractor.PooledFeatures` is the model (plain torch),
:class:`gaft.modules.extractor.HazardFeatureExtractor` its LightningModule (steps only), and
:class:`Stage2Runner` the engine around them that owns what one evaluation is — the method, run, output and
cache folders, the ablation's group and setting, the protocol (:class:`Stage2Settings`) — and runs it:

1. the feature cache is looked up for every requested pooling; when all are there, no image is read and
   the backbone does not run;
2. otherwise the trainer's test/predict loop runs the extractor (one backbone forward per batch, every
   pooling from the same tokens, gathered from every process), and rank 0 stores every pooling in the cache;
3. rank 0 writes ``OUT/features_<pooling>.npz`` and, for an evaluation (:meth:`Stage2Runner.evaluate`,
   ``gaft test``), runs :func:`gaft.evaluation.protocol.run_protocol` on the primary (first) pooling,
   writing ``results.csv`` and ``summary.json`` into the output folder; ``gaft predict`` stops after 2.

A probe config's ``model:`` section describes one evaluation, so it names :func:`hazard_evaluation` as its
``class_path``: that builds the extractor from the model's arguments and hands the run settings to the runner
beside it (``extractor.evaluation``; the module itself never reads them).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import lightning.pytorch as pl

from gaft.backbone import BackboneConfig
from gaft.errors import UserError
from gaft.evaluation.cache import FeatureCache, cache_key
from gaft.evaluation.features import FeatureTable, save_features
from gaft.evaluation.protocol import ProtocolConfig, check_folder, run_protocol
from gaft.io import file_sha256
from gaft.modules.extractor import DEFAULT_POOLING, HazardFeatureExtractor, check_poolings


class Stage2ConfigError(UserError, TypeError):
    """A Stage 2 run of a model that carries no run settings (a config naming the extractor class itself)."""


@dataclass
class Stage2Settings:
    """What one Stage 2 evaluation is, apart from its model: the settings the runner owns.

    Args:
        method: method name in the outputs and the report (``frozen_rollout``, ``gaft_qkv_mlp``, ...); required,
            since the report's tables are keyed by it.
        protocol: protocol settings (repetitions, seed, folds, beta, normal_split_by, chunk, probe).
        run: Stage-1 run index (seed) of the adapter, recorded for pairing; ``None`` for frozen.
        out_dir: output folder; may use ``{method}``, ``{run}`` and ``{pooling}`` (the primary pooling).
        cache_dir: feature cache folder; may use ``{out_dir}``; ``None`` computes the features every time.
        group, setting: ablation family and value of this run (Table 3), recorded in ``summary.json``; both
            or neither.
    """

    method: str
    protocol: ProtocolConfig = field(default_factory=ProtocolConfig)
    run: int | None = None
    out_dir: str = "runs/probe/{method}"
    cache_dir: str | None = "{out_dir}/cache"
    group: str | None = None
    setting: str | int | float | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.method, str) or not self.method:
            raise ValueError(f"model.method must name the evaluated method (e.g. gaft_qkv_mlp), got {self.method!r}")
        if (self.group is None) != (self.setting is None):
            raise ValueError(f"model.group and model.setting go together (Table 3 row), got {self.group!r} and "
                             f"{self.setting!r}")
        if "{run}" in str(self.out_dir) and self.run is None:
            raise ValueError(f"out_dir {self.out_dir!r} uses {{run}} but no run index is set (--model.run N)")
        self.protocol = ProtocolConfig.coerce(self.protocol)

    @property
    def ablation(self) -> dict[str, str]:
        """``{"group", "setting"}`` of an ablation run (strings, as ``summary.json`` records them), else empty."""
        return {} if self.group is None else {"group": str(self.group), "setting": str(self.setting)}

    def folders(self, primary_pooling: str) -> tuple[Path, str | None]:
        """``(output folder, cache folder or None)`` with their templates filled in."""
        out_dir = Path(str(self.out_dir).format(method=self.method, run=self.run, pooling=primary_pooling))
        cache_dir = None if self.cache_dir is None else str(self.cache_dir).format(out_dir=out_dir)
        return out_dir, cache_dir


def hazard_evaluation(
    method: str,
    backbone: BackboneConfig | None = None,
    adapter: str | None = None,
    pooling: list[str] | str = DEFAULT_POOLING,
    protocol: ProtocolConfig | None = None,
    run: int | None = None,
    out_dir: str = "runs/probe/{method}",
    cache_dir: str | None = "{out_dir}/cache",
    require_adapter: bool = False,
    group: str | None = None,
    setting: str | int | float | None = None,
) -> HazardFeatureExtractor:
    """One Stage 2 evaluation (the ``model:`` section of a probe config): the extractor, with its run settings.

    Args:
        method, protocol, run, out_dir, cache_dir, group, setting: the run settings (:class:`Stage2Settings`).
            Give several evaluations of one backbone the same ``cache_dir`` (a study does) so that they share
            one backbone forward. Without ``group``/``setting``, the adapter file's recorded ablation gives
            them (:func:`recorded_ablation`); the flags only override.
        backbone, adapter, pooling, require_adapter: the model
            (:class:`gaft.modules.extractor.HazardFeatureExtractor`).
    """
    check_poolings(pooling)  # before the settings, so that a bad pooling is named first
    if group is None and setting is None and adapter is not None:
        group, setting = recorded_ablation(adapter)
    settings = Stage2Settings(method, ProtocolConfig.coerce(protocol), run, out_dir, cache_dir, group, setting)
    extractor = HazardFeatureExtractor(backbone=backbone, adapter=adapter, pooling=pooling,
                                       require_adapter=require_adapter)
    extractor.evaluation = settings
    return extractor


def recorded_ablation(adapter_file: str | Path) -> tuple[str | None, str | None]:
    """``(group, setting)`` of the Table 3 row an adapter file records, or ``(None, None)``.

    Stage 1 writes it under ``training.ablation`` (``model.ablation`` of ``configs/ablations/*.yaml``,
    :class:`gaft.modules.stage1.GeoAnchoredAdaptation`). A missing or unreadable file is left to the
    extractor, which names it.
    """
    from gaft.adapters.io import read_adapter_record

    try:
        ablation = (read_adapter_record(adapter_file).get("training") or {}).get("ablation")
    except (OSError, ValueError):
        return None, None
    if not isinstance(ablation, dict) or ablation.get("group") is None or ablation.get("setting") is None:
        return None, None
    return str(ablation["group"]), str(ablation["setting"])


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


class Stage2Runner:
    """Runs one Stage 2 evaluation of ``model`` with ``settings`` on ``trainer`` (see the module docstring).

    Args:
        model: the feature extractor.
        settings: the run settings (default: the ones :func:`hazard_evaluation` gave the model).
        trainer: the Lightning Trainer of the feature extraction.
        out_dir: where the outputs go instead of the settings' folder (``gaft probe fit --out``).
    """

    def __init__(self, model: HazardFeatureExtractor, trainer: pl.Trainer, settings: Stage2Settings | None = None,
                 out_dir: str | Path | None = None) -> None:
        settings = settings if settings is not None else getattr(model, "evaluation", None)
        if settings is None:
            raise Stage2ConfigError("model.class_path: a Stage 2 evaluation names "
                                    "gaft.pipelines.hazard.hazard_evaluation (which takes method, out_dir, protocol, "
                                    "... beside the extractor's arguments), not the extractor class itself")
        self.model, self.trainer, self.settings = model, trainer, settings
        self.out_dir, self.cache_dir = settings.folders(model.primary_pooling)
        if out_dir is not None:
            self.out_dir = Path(out_dir)

    def check_folder(self) -> None:
        """Refuse, before any work, an output folder holding another method's, run's or protocol's evaluation."""
        check_folder(self.out_dir, self.settings.protocol, self.settings.method, self.settings.run)

    # features -------------------------------------------------------------------------------------
    def _cached(self, records: dict[str, tuple[str, dict[str, Any]]], rows) -> dict[str, FeatureTable] | None:
        """Every pooling's table from the cache, or None when one is missing (every rank reads the same files)."""
        if self.cache_dir is None:
            return None
        cache = FeatureCache(self.cache_dir)
        tables = {}
        for p, (key, _) in records.items():
            table = cache.get(key, frame_id=rows.frame_id)
            if table is None:
                return None
            tables[p] = table
        return tables

    def _run_loop(self, datamodule, records, loop: str, ckpt_path: str | None) -> dict[str, FeatureTable]:
        """The extractor's ``loop`` over the hazard set; rank 0 stores every pooling in the cache."""
        model, trainer, rows = self.model, self.trainer, datamodule.rows
        run = trainer.test if loop == "test" else trainer.predict
        kwargs = {"verbose": False} if loop == "test" else {"return_predictions": False}
        run(model, datamodule=datamodule, ckpt_path=ckpt_path, **kwargs)
        features = model.take_features()
        cache = FeatureCache(self.cache_dir) if self.cache_dir is not None and trainer.is_global_zero else None
        tables = {}
        for p in model.poolings:
            key, record = records[p]
            tables[p] = FeatureTable(
                features=features[p], label=rows.label, scenario=rows.scenario, source=rows.source,
                is_augmented=rows.is_augmented, frame_id=rows.frame_id, sequence=rows.sequence,
                meta={"pooling": p, "cache_key": key}, origin=f"features of {self.settings.method} ({p})",
            )
            if cache is not None:
                cache.put(key, tables[p], record)
        return tables

    def _meta(self, pooling: str, key: str) -> dict[str, Any]:
        model = self.model
        return {
            "method": self.settings.method,
            "run": self.settings.run,
            "pooling": pooling,
            "adapter_params": model.adapter_params,
            "adapter_file": Path(model.adapter_file).name if model.adapter_file else None,
            "backbone": model.backbone_config.name,
            "cache_key": key,
        }

    def extract(self, datamodule, loop: str = "predict", ckpt_path: str | None = None) -> ExtractedFeatures:
        """Feature tables of every requested pooling, from the cache or by running ``loop`` (``test``/``predict``).

        Every rank returns the tables; only rank 0 writes (cache entries and ``OUT/features_<pooling>.npz``).
        """
        self.model.check_datamodule(datamodule)
        datamodule.setup(loop)
        records = cache_records(self.model, datamodule)
        tables = self._cached(records, datamodule.rows)
        from_cache = tables is not None
        images = 0
        if tables is None:
            tables = self._run_loop(datamodule, records, loop, ckpt_path)
            images = self.model.images_forwarded
        for p, table in tables.items():
            table.meta = self._meta(p, records[p][0])
        if self.trainer.is_global_zero:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            for p, table in tables.items():
                save_features(self.out_dir / f"features_{p}.npz", table)
        self.trainer.strategy.barrier()
        return ExtractedFeatures(tables, from_cache, {p: k for p, (k, _) in records.items()}, images)

    # the protocol ---------------------------------------------------------------------------------
    def evaluate(self, datamodule, ckpt_path: str | None = None) -> dict[str, Any] | None:
        """Features (see :meth:`extract`) and the repeated-LOSO protocol on the primary pooling.

        Returns the summary on rank 0 (``None`` on the other ranks, which only help extracting).
        """
        self.check_folder()
        extracted = self.extract(datamodule, loop="test", ckpt_path=ckpt_path)
        summary = None
        if self.trainer.is_global_zero:
            summary = run_protocol(extracted.tables[self.model.primary_pooling], self.out_dir,
                                   self.settings.protocol, self._summary_header(extracted))
            self._log(summary)
        self.trainer.strategy.barrier()
        return summary

    def _summary_header(self, extracted: ExtractedFeatures) -> dict[str, Any]:
        model, settings, pooling = self.model, self.settings, self.model.primary_pooling
        return {
            "method": settings.method,
            "run": settings.run,
            "adapter_params": model.adapter_params,
            "features_file": f"features_{pooling}.npz",
            "feature_cache": {"hit": extracted.from_cache, "key": extracted.keys[pooling],
                              "images_forwarded": extracted.images_forwarded},
            "backbone": {"name": model.backbone_config.name, "weights_sha256": model.weights_sha256},
            "adapter_file": model.adapter_file,
            **settings.ablation,
        }

    def _log(self, summary: dict[str, Any]) -> None:
        metrics = {f"loso/{k}": v["mean"] for k, v in summary["metrics"].items() if v["mean"] is not None}
        logger = self.trainer.logger
        if metrics and logger is not None:
            logger.log_metrics(metrics)
            logger.save()


def extract_features(trainer: pl.Trainer, extractor: HazardFeatureExtractor, datamodule, loop: str = "predict",
                     ckpt_path: str | None = None, out_dir: str | Path | None = None) -> ExtractedFeatures:
    """:meth:`Stage2Runner.extract` of an extractor built by :func:`hazard_evaluation`."""
    return Stage2Runner(extractor, trainer, out_dir=out_dir).extract(datamodule, loop=loop, ckpt_path=ckpt_path)


def evaluate(trainer: pl.Trainer, extractor: HazardFeatureExtractor, datamodule,
             ckpt_path: str | None = None) -> dict[str, Any] | None:
    """:meth:`Stage2Runner.evaluate` of an extractor built by :func:`hazard_evaluation`."""
    return Stage2Runner(extractor, trainer).evaluate(datamodule, ckpt_path=ckpt_path)
