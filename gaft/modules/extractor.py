"""Stage 2 feature extraction as a LightningModule: pooled features of the hazard set (model work only).

:class:`HazardFeatureExtractor` holds the frozen (optionally adapted) backbone. Its ``predict_step`` /
``test_step`` run one backbone forward per batch (with attention only when ``rollout`` is requested)
and pool every requested mode from the same tokens; at the end of the loop the features and row
indices are gathered from every process (rows a distributed sampler repeated are dropped by index)
and :meth:`take_features` hands them over in row order.

What to do with the features — the feature cache, the feature files, the repeated-LOSO protocol — is
the evaluation pipeline's (:mod:`gaft.pipelines.hazard`), which ``gaft test`` / ``gaft predict`` call.
The extractor's remaining arguments (``protocol``, ``out_dir``, ``cache_dir``, ``method``, ``run``,
``group``, ``setting``) are the settings of that pipeline, kept here so that one ``model:`` section of
a probe config describes one evaluation.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import numpy as np
import torch
from torch import Tensor

from gaft.backbone import BackboneConfig, attention_rollout
from gaft.evaluation.protocol import ProtocolConfig
from gaft.heads.pooling import POOLING_MODES, pool_features

DEFAULT_POOLING = ["rollout", "mean", "cls"]


class HazardFeatureExtractor(pl.LightningModule):
    """Frozen (optionally adapted) backbone → pooled features of every hazard row.

    Args:
        method: method name in the outputs and the report (``frozen_rollout``, ``gaft_qkv_mlp``, ...); required,
            since the report's tables are keyed by it.
        backbone: the backbone (``--model.backbone.weights FILE`` for DINOv2's weights).
        adapter: adapter file of Stage 1 (``.safetensors`` from :func:`gaft.adapters.io.save_adapter`);
            ``None`` evaluates the frozen backbone.
        pooling: pooling(s) to extract and cache (``rollout``, ``mean``, ``cls``); the first is the
            primary one the protocol runs on.
        protocol: protocol settings (repetitions, seed, folds, beta, normal_split_by, chunk, probe).
        run: Stage-1 run index (seed) of the adapter, recorded for pairing; ``None`` for frozen.
        out_dir: output folder; may use ``{method}``, ``{run}`` and ``{pooling}`` (the primary pooling).
        cache_dir: feature cache folder; may use ``{out_dir}`` (default: ``OUT/cache``, inside the output folder).
            Give several evaluations of one backbone the same folder (a study does) so that they share one
            backbone forward; ``None`` computes the features every time.
        require_adapter: refuse to run without ``adapter`` (set by configs of adapted methods).
        group, setting: ablation family and value of this run (``beta_kl`` / ``0.001``, ``rank`` / ``8``,
            ``prior`` / ``height_band``, ``pooling`` / ``cls``), recorded in ``summary.json`` for Table 3;
            both or neither.
    """

    def __init__(
        self,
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
    ) -> None:
        super().__init__()
        if not isinstance(method, str) or not method:
            raise ValueError(f"model.method must name the evaluated method (e.g. gaft_qkv_mlp), got {method!r}")
        self.method = method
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
        self.cache_dir = cache_dir  # may name {out_dir}: resolved below
        if adapter is None:
            self.adapter = None
            self.backbone = self.backbone_config.build()
            self.adapter_params = 0
        else:
            from gaft.adapters.io import load_adapter

            self.adapter = load_adapter(adapter, self.backbone_config)
            self.backbone = self.adapter.backbone
            self.adapter_params = int(self.adapter.num_parameters())
        self.backbone.requires_grad_(False)
        self.backbone.eval()
        self.out_dir = self._format_out_dir(out_dir)
        if self.cache_dir is not None:
            self.cache_dir = self.cache_dir.format(out_dir=self.out_dir)
        self.images_forwarded = 0  # images that went through the backbone in this process
        self._buffers: dict[str, list[Tensor]] = {}
        self._gathered: dict[str, np.ndarray] | None = None

    def _format_out_dir(self, template: str) -> Path:
        if "{run}" in template and self.run_index is None:
            raise ValueError(f"out_dir {template!r} uses {{run}} but no run index is set (--model.run N)")
        return Path(template.format(method=self.method, run=self.run_index, pooling=self.poolings[0]))

    @property
    def primary_pooling(self) -> str:
        return self.poolings[0]

    @property
    def weights_sha256(self) -> str:
        """sha256 of the backbone's weights (a file is read once per process: :func:`gaft.io.file_sha256`)."""
        return self.backbone_config.weights_hash()

    def backbone_record(self) -> dict[str, Any]:
        """What the features depend on in the backbone (part of the feature-cache key)."""
        return self.backbone_config.identity(self.weights_sha256, self.backbone).cache_key()

    def setup(self, stage: str) -> None:
        if stage not in ("test", "predict"):
            raise RuntimeError(f"HazardFeatureExtractor has no {stage!r} loop; use 'gaft test' or 'gaft predict'")
        self.check_datamodule(getattr(self.trainer, "datamodule", None))

    def check_datamodule(self, dm) -> None:
        """Refuse a data module that is not a hazard set, or that serves images of another size."""
        if dm is None or not hasattr(type(dm), "rows") or not hasattr(type(dm), "cache_settings"):
            raise RuntimeError(
                "HazardFeatureExtractor runs on a HazardDataModule (data.class_path: "
                "gaft.data.hazard_datamodule.HazardDataModule); got " + type(dm).__name__
            )
        if dm.size != self.backbone_config.img_size:
            raise ValueError(
                f"data.size {dm.size} differs from model.backbone.img_size {self.backbone_config.img_size}; "
                "set both to the same value"
            )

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

    def _step(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        feats = self.extract(batch["image"])
        self._buffers.setdefault("index", []).append(batch["index"])
        for p, f in feats.items():
            self._buffers.setdefault(p, []).append(f)
        self.images_forwarded += int(batch["image"].shape[0])
        return feats

    def on_test_epoch_start(self) -> None:
        self._buffers, self._gathered = {}, None

    def on_predict_epoch_start(self) -> None:
        self._buffers, self._gathered = {}, None

    def test_step(self, batch: dict[str, Tensor], batch_idx: int) -> None:
        self._step(batch)

    def predict_step(self, batch: dict[str, Tensor], batch_idx: int, dataloader_idx: int = 0) -> None:
        self._step(batch)

    def on_test_epoch_end(self) -> None:
        self._gathered = self._gather_features()

    def on_predict_epoch_end(self) -> None:
        self._gathered = self._gather_features()

    def take_features(self) -> dict[str, np.ndarray]:
        """``{pooling: [N, D]}`` of the last test/predict loop, in row order (on every rank); then forgets them."""
        if self._gathered is None:
            raise RuntimeError("no features: run a test or predict loop of the extractor first")
        features, self._gathered = self._gathered, None
        return features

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

    def _gather_features(self) -> dict[str, np.ndarray]:
        dim = self.backbone.embed_dim
        n_rows = len(self.trainer.datamodule.rows)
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
        self._buffers = {}
        return out
