"""Stage 2 as a LightningModule: pooled features of the hazard set, then the repeated-LOSO protocol.

``gaft test --config configs/probe/<method>.yaml`` runs :class:`HazardFeatureExtractor` on a
:class:`gaft.data.hazard_datamodule.HazardDataModule`:

1. ``setup``: the feature cache is looked up for every requested pooling. When all are there, the
   data module is switched to ``metadata_only`` (batches carry row indices, no image is read) and
   the steps skip the backbone, so a cached backbone costs one pass over integers.
2. ``test_step`` / ``predict_step``: one backbone forward per batch (with attention only when
   ``rollout`` is requested), every requested pooling from the same tokens.
3. Epoch end: features and row indices are gathered from every process (rows a distributed sampler
   repeated to even out the ranks are dropped by index); rank 0 stores every pooling in the cache,
   writes ``OUT/features_<pooling>.npz`` and, in the test loop, runs :func:`run_protocol` on the
   primary pooling (the first one), writing ``results.csv`` and ``summary.json`` into ``out_dir``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import numpy as np
import torch
from torch import Tensor

from gaft.backbone import BackboneConfig, attention_rollout
from gaft.evaluation.cache import FeatureCache, cache_key, file_sha256
from gaft.evaluation.features import FeatureTable, save_features
from gaft.heads.pooling import POOLING_MODES, pool_features
from gaft.heads.probe import ProbeConfig

DEFAULT_POOLING = ["rollout", "mean", "cls"]


@dataclass
class ProtocolConfig:
    """Settings of the repeated-LOSO protocol (defaults: SPEC §9); see :func:`gaft.evaluation.protocol.run_protocol`."""

    repetitions: int = 50
    seed: int = 0
    folds: int = 5
    beta: float = 2.0
    normal_split_by: str = "frame"
    chunk: int = 10  # repetitions whose probes train in one batch
    probe: ProbeConfig = field(default_factory=ProbeConfig)
    tensorboard: bool = True
    progress: bool = True

    @classmethod
    def coerce(cls, value: ProtocolConfig | dict | None) -> ProtocolConfig:
        if value is None:
            return cls()
        if isinstance(value, cls):
            return value
        if not isinstance(value, dict):
            raise TypeError(f"protocol must be a ProtocolConfig or a dict, got {type(value).__name__}")
        unknown = sorted(set(value) - set(cls.__dataclass_fields__))
        if unknown:
            raise ValueError(f"unknown protocol key(s) {unknown}; known: {sorted(cls.__dataclass_fields__)}")
        args = dict(value)
        if isinstance(args.get("probe"), dict):
            args["probe"] = ProbeConfig(**args["probe"])
        return cls(**args)


class HazardFeatureExtractor(pl.LightningModule):
    """Frozen (optionally adapted) backbone → pooled features of the hazard set → LOSO protocol.

    Args:
        backbone: the backbone (``--model.backbone.weights FILE`` for DINOv2's weights).
        adapter: adapter file of Stage 1 (``.safetensors`` from :func:`gaft.adapters.io.save_adapter`);
            ``None`` evaluates the frozen backbone.
        pooling: pooling(s) to extract and cache (``rollout``, ``mean``, ``cls``); the first is the
            primary one the protocol runs on.
        protocol: protocol settings (repetitions, seed, folds, beta, normal_split_by, chunk, probe).
        method: method name in the outputs; default ``frozen`` without adapter, else ``gaft_<adapter>``.
        run: Stage-1 run index (seed) of the adapter, recorded for pairing; ``None`` for frozen.
        out_dir: output folder; may use ``{method}``, ``{run}`` and ``{pooling}`` (the primary pooling).
        cache_dir: feature cache folder; ``None`` computes the features every time.
        require_adapter: refuse to run without ``adapter`` (set by configs of adapted methods).
        group, setting: ablation family and value of this run (``beta_kl`` / ``0.001``, ``rank`` / ``8``,
            ``prior`` / ``height_band``, ``pooling`` / ``cls``), recorded in ``summary.json`` for Table 3;
            both or neither.
    """

    def __init__(
        self,
        backbone: BackboneConfig | None = None,
        adapter: str | None = None,
        pooling: list[str] | str = DEFAULT_POOLING,
        protocol: ProtocolConfig | None = None,
        method: str | None = None,
        run: int | None = None,
        out_dir: str = "runs/probe/{method}",
        cache_dir: str | None = None,
        require_adapter: bool = False,
        group: str | None = None,
        setting: str | int | float | None = None,
    ) -> None:
        super().__init__()
        if (group is None) != (setting is None):
            raise ValueError(f"model.group and model.setting go together (Table 3 row), got {group!r} and {setting!r}")
        self.ablation = {} if group is None else {"group": str(group), "setting": str(setting)}
        self.backbone_config = backbone or BackboneConfig()
        self.poolings = [pooling] if isinstance(pooling, str) else list(pooling)
        unknown = [p for p in self.poolings if p not in POOLING_MODES]
        if not self.poolings or unknown or len(set(self.poolings)) != len(self.poolings):
            raise ValueError(
                f"pooling must list distinct modes of {', '.join(POOLING_MODES)}, got {self.poolings}"
            )
        if require_adapter and adapter is None:
            raise ValueError("this config evaluates an adapted backbone: pass the Stage-1 adapter file with "
                             "--model.adapter FILE.safetensors")
        self.protocol = ProtocolConfig.coerce(protocol)
        self.adapter_file = adapter
        self.run_index = run
        self.cache_dir = cache_dir
        if adapter is None:
            self.adapter = None
            self.backbone = self.backbone_config.build()
            self.adapter_params = 0
            self.method = method or "frozen"
        else:
            from gaft.adapters.io import load_adapter

            self.adapter = load_adapter(adapter, self.backbone_config)
            self.backbone = self.adapter.backbone
            self.adapter_params = int(self.adapter.num_parameters())
            spec = self.adapter.config()
            self.method = method or f"gaft_{spec.get('name') or spec['class_path'].rsplit('.', 1)[-1]}"
        self.backbone.requires_grad_(False)
        self.backbone.eval()
        self.out_dir = self._format_out_dir(out_dir)
        self.features_from_cache = False
        self.images_forwarded = 0  # images that went through the backbone in this process
        self._keys: dict[str, tuple[str, dict[str, Any]]] = {}
        self._cached: dict[str, FeatureTable] = {}
        self._buffers: dict[str, list[Tensor]] = {}
        self._weights_sha256: str | None = None

    def _format_out_dir(self, template: str) -> Path:
        if "{run}" in template and self.run_index is None:
            raise ValueError(f"out_dir {template!r} uses {{run}} but no run index is set (--model.run N)")
        return Path(template.format(method=self.method, run=self.run_index, pooling=self.poolings[0]))

    @property
    def primary_pooling(self) -> str:
        return self.poolings[0]

    @property
    def weights_sha256(self) -> str:
        """sha256 of the backbone's weights (hashed once: a weights file is read whole)."""
        if self._weights_sha256 is None:
            self._weights_sha256 = self.backbone_config.weights_hash()
        return self._weights_sha256

    # features -------------------------------------------------------------------------------------
    @torch.no_grad()
    def extract(self, images: Tensor) -> dict[str, Tensor]:
        """Pooled features of normalised ``images`` [B, 3, S, S] → {pooling: [B, D] float32}."""
        need_rollout = "rollout" in self.poolings
        out = self.backbone(images, return_attention=need_rollout)
        a = None
        if need_rollout:
            a, _ = attention_rollout(out.attentions, out.num_prefix_tokens, self.backbone.grid_size, out_size=None)
        return {p: pool_features(out.cls.float(), out.patches.float(), a, p) for p in self.poolings}

    # cache ----------------------------------------------------------------------------------------
    def _backbone_record(self) -> dict[str, Any]:
        c = self.backbone_config
        return {
            "name": c.name,
            "weights_sha256": self.weights_sha256,
            "img_size": int(c.img_size),
            "depth": self.backbone.depth,
            "embed_dim": self.backbone.embed_dim,
            "num_heads": self.backbone.num_heads,
        }

    def cache_records(self, datamodule) -> dict[str, tuple[str, dict[str, Any]]]:
        """{pooling: (cache key, record)} for this backbone, adapter and hazard set."""
        adapter = {"sha256": file_sha256(self.adapter_file), "file": Path(self.adapter_file).name} \
            if self.adapter_file else "none"
        base = {"backbone": self._backbone_record(), "adapter": adapter, "data": datamodule.cache_settings()}
        return {p: (cache_key({**base, "pooling": p}), {**base, "pooling": p}) for p in self.poolings}

    def _datamodule(self):
        dm = getattr(self.trainer, "datamodule", None)
        if dm is None or not hasattr(dm, "rows") or not hasattr(dm, "cache_settings"):
            raise RuntimeError(
                "HazardFeatureExtractor runs on a HazardDataModule (data.class_path: "
                "gaft.data.hazard_datamodule.HazardDataModule); got " + type(dm).__name__
            )
        return dm

    def setup(self, stage: str) -> None:
        if stage not in ("test", "predict"):
            raise RuntimeError(f"HazardFeatureExtractor has no {stage!r} loop; use 'gaft test' or 'gaft predict'")
        dm = self._datamodule()
        if dm.size != self.backbone_config.img_size:
            raise ValueError(
                f"data.size {dm.size} differs from model.backbone.img_size {self.backbone_config.img_size}; "
                "set both to the same value"
            )
        self._keys = self.cache_records(dm)
        self._cached = {}
        hit = False
        if self.cache_dir is not None and self.trainer.is_global_zero:
            cache = FeatureCache(self.cache_dir)
            for p, (key, _) in self._keys.items():
                table = cache.get(key, frame_id=dm.rows.frame_id)
                if table is None:
                    break
                self._cached[p] = table
            hit = len(self._cached) == len(self.poolings)
        # every rank must agree, or some would run collectives the others skip
        self.features_from_cache = bool(self.trainer.strategy.broadcast(hit, src=0))
        if not self.features_from_cache:
            self._cached = {}
        dm.metadata_only = self.features_from_cache

    # loops ----------------------------------------------------------------------------------------
    def _step(self, batch: dict[str, Tensor]) -> None:
        if self.features_from_cache:
            return
        feats = self.extract(batch["image"])
        self._buffers.setdefault("index", []).append(batch["index"])
        for p, f in feats.items():
            self._buffers.setdefault(p, []).append(f)
        self.images_forwarded += int(batch["image"].shape[0])

    def on_test_epoch_start(self) -> None:
        self._buffers = {}

    def on_predict_epoch_start(self) -> None:
        self._buffers = {}

    def test_step(self, batch: dict[str, Tensor], batch_idx: int) -> None:
        self._step(batch)

    def predict_step(self, batch: dict[str, Tensor], batch_idx: int, dataloader_idx: int = 0) -> None:
        self._step(batch)

    def on_test_epoch_end(self) -> None:
        self._finish(evaluate=True)

    def on_predict_epoch_end(self) -> None:
        self._finish(evaluate=False)

    # gathering ------------------------------------------------------------------------------------
    def _gather_rows(self, x: Tensor) -> Tensor:
        """Rows of every process, concatenated in rank order: [n_local, ...] → [n_total, ...]."""
        if self.trainer.world_size == 1:
            return x
        counts = self.all_gather(torch.tensor([x.shape[0]], device=self.device)).reshape(-1)  # [W]
        width = int(counts.max())
        padded = torch.cat([x, x.new_zeros((width - x.shape[0], *x.shape[1:]))])  # all_gather needs equal shapes
        everything = self.all_gather(padded)  # [W, width, ...]
        return torch.cat([everything[r, : int(counts[r])] for r in range(everything.shape[0])])

    def _gathered_features(self, n_rows: int) -> dict[str, np.ndarray]:
        dim = self.backbone.embed_dim
        index = torch.cat(self._buffers["index"]).to(self.device) if "index" in self._buffers \
            else torch.zeros(0, dtype=torch.long, device=self.device)
        index = self._gather_rows(index).cpu().numpy()  # [n_total], repeats from sampler padding
        rows, first = np.unique(index, return_index=True)
        if len(rows) != n_rows or (rows != np.arange(n_rows)).any():
            raise RuntimeError(f"features of {n_rows - len(rows)} of {n_rows} hazard rows are missing after gathering;"
                               " the test/predict loop must see every row (do not limit its batches)")
        out = {}
        for p in self.poolings:
            local = torch.cat(self._buffers[p]) if p in self._buffers else torch.zeros(0, dim, device=self.device)
            out[p] = self._gather_rows(local).cpu().numpy()[first]  # [N, D] in row order
        return out

    # outputs --------------------------------------------------------------------------------------
    def _meta(self, pooling: str, key: str) -> dict[str, Any]:
        return {
            "method": self.method,
            "run": self.run_index,
            "pooling": pooling,
            "adapter_params": self.adapter_params,
            "adapter_file": Path(self.adapter_file).name if self.adapter_file else None,
            "backbone": self.backbone_config.name,
            "cache_key": key,
        }

    def _finish(self, evaluate: bool) -> None:
        dm = self._datamodule()
        rows = dm.rows
        features = None if self.features_from_cache else self._gathered_features(len(rows))
        self._buffers = {}
        if self.trainer.is_global_zero:
            tables = self._tables(rows, features)
            self.out_dir.mkdir(parents=True, exist_ok=True)
            for p, table in tables.items():
                save_features(self.out_dir / f"features_{p}.npz", table)
            if evaluate:
                self._evaluate(tables[self.primary_pooling])
        self.trainer.strategy.barrier()

    def _tables(self, rows, features: dict[str, np.ndarray] | None) -> dict[str, FeatureTable]:
        cache = FeatureCache(self.cache_dir) if self.cache_dir is not None else None
        tables = {}
        for p in self.poolings:
            key, record = self._keys[p]
            if features is None:
                table = self._cached[p]
            else:
                table = FeatureTable(
                    features=features[p],
                    label=rows.label,
                    scenario=rows.scenario,
                    source=rows.source,
                    is_augmented=rows.is_augmented,
                    frame_id=rows.frame_id,
                    sequence=rows.sequence,
                    meta={"pooling": p, "cache_key": key},
                    origin=f"features of {self.method} ({p})",
                )
                if cache is not None:
                    cache.put(key, table, record)
            table.meta = self._meta(p, key)
            tables[p] = table
        return tables

    def _evaluate(self, table: FeatureTable) -> dict[str, Any]:
        from gaft.evaluation.protocol import run_protocol

        cfg = self.protocol
        summary = run_protocol(
            table,
            self.out_dir,
            repetitions=cfg.repetitions,
            seed=cfg.seed,
            folds=cfg.folds,
            beta=cfg.beta,
            probe=cfg.probe,
            normal_split_by=cfg.normal_split_by,
            method=self.method,
            run=self.run_index,
            adapter_params=self.adapter_params,
            chunk=cfg.chunk,
            progress=cfg.progress,
            tensorboard=cfg.tensorboard,
            extra_summary={
                "features_file": f"features_{self.primary_pooling}.npz",
                "feature_cache": {
                    "hit": self.features_from_cache,
                    "key": table.meta["cache_key"],
                    "images_forwarded": self.images_forwarded,
                },
                "backbone": {"name": self.backbone_config.name, "weights_sha256": self.weights_sha256},
                "adapter_file": self.adapter_file,
                **self.ablation,
            },
        )
        metrics = {f"loso/{k}": v["mean"] for k, v in summary["metrics"].items() if v["mean"] is not None}
        if metrics:
            self.log_dict(metrics, rank_zero_only=True)
        return summary

