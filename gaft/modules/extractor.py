"""Stage 2 feature extraction: a pure torch model of pooled features and its thin LightningModule.

:class:`PooledFeatures` is the model (plain ``nn.Module``, no Lightning): the frozen (optionally adapted)
backbone and the requested poolings; one backbone forward per batch (with attention only when ``rollout``
is requested) gives every pooling from the same tokens.

:class:`HazardFeatureExtractor` wraps it with the steps only: its ``predict_step`` / ``test_step`` run the
model on a batch, and at the end of the loop the features and row indices are gathered from every process
(rows a distributed sampler repeated are dropped by index); :meth:`~HazardFeatureExtractor.take_features`
hands them over in row order.

The run around it — the evaluated method, run index, output and cache folders, the ablation's group and
setting, the protocol, the feature cache and the feature files — belongs to the Stage 2 runner
(:mod:`gaft.pipelines.hazard`), which ``gaft test`` / ``gaft predict`` call.
"""

from __future__ import annotations

from typing import Any

import lightning.pytorch as pl
import numpy as np
import torch
from torch import Tensor, nn

from gaft.backbone import BackboneConfig, attention_rollout
from gaft.heads.pooling import POOLING_MODES, pool_features

DEFAULT_POOLING = ["rollout", "mean", "cls"]


def check_poolings(pooling: list[str] | str) -> list[str]:
    """``pooling`` as a list of distinct known modes (the first is the primary one), or a ``ValueError``."""
    poolings = [pooling] if isinstance(pooling, str) else list(pooling)
    unknown = [p for p in poolings if p not in POOLING_MODES]
    if not poolings or unknown or len(set(poolings)) != len(poolings):
        raise ValueError(f"pooling must list distinct modes of {', '.join(POOLING_MODES)}, got {poolings}")
    return poolings


class PooledFeatures(nn.Module):
    """Frozen backbone (with the adapter of a Stage 1 file, if any) → ``{pooling: [B, D]}`` of an image batch.

    Args:
        backbone: the backbone (preset, weights file, size).
        adapter: adapter file of Stage 1 (``.safetensors`` from :func:`gaft.adapters.io.save_adapter`);
            ``None`` keeps the backbone frozen as it is.
        pooling: pooling(s) to compute (``rollout``, ``mean``, ``cls``); the first is the primary one.
    """

    def __init__(self, backbone: BackboneConfig, adapter: str | None = None,
                 pooling: list[str] | str = DEFAULT_POOLING) -> None:
        super().__init__()
        self.backbone_config = backbone
        self.poolings = check_poolings(pooling)
        self.adapter_file = adapter
        if adapter is None:
            self.adapter = None
            self.backbone = backbone.build()
            self.adapter_params = 0
        else:
            from gaft.adapters.io import load_adapter

            self.adapter = load_adapter(adapter, backbone)
            self.backbone = self.adapter.backbone
            self.adapter_params = int(self.adapter.num_parameters())
        self.backbone.requires_grad_(False)
        self.backbone.eval()

    @torch.no_grad()
    def forward(self, images: Tensor) -> dict[str, Tensor]:
        """Pooled features of normalised ``images`` [B, 3, S, S] → {pooling: [B, D] float32}."""
        need_rollout = "rollout" in self.poolings
        out = self.backbone(images, return_attention=need_rollout)
        a = None
        if need_rollout:
            a, _ = attention_rollout(out.attentions, out.num_prefix_tokens, self.backbone.grid_size, out_size=None)
        return {p: pool_features(out.cls.float(), out.patches.float(), a, p) for p in self.poolings}


class HazardFeatureExtractor(pl.LightningModule):
    """The test/predict steps of :class:`PooledFeatures` over a hazard set, gathered in row order.

    Args:
        backbone: the backbone (``--model.backbone.weights FILE`` for DINOv2's weights).
        adapter: adapter file of Stage 1; ``None`` evaluates the frozen backbone.
        pooling: pooling(s) to extract (``rollout``, ``mean``, ``cls``); the first is the primary one the
            protocol runs on.
        require_adapter: refuse to run without ``adapter`` (set by configs of adapted methods).
    """

    def __init__(
        self,
        backbone: BackboneConfig | None = None,
        adapter: str | None = None,
        pooling: list[str] | str = DEFAULT_POOLING,
        require_adapter: bool = False,
    ) -> None:
        super().__init__()
        if require_adapter and adapter is None:
            raise ValueError("this config evaluates an adapted backbone: pass the Stage-1 adapter file with "
                             "--model.adapter FILE.safetensors")
        self.model = PooledFeatures(backbone or BackboneConfig(), adapter, pooling)
        self.images_forwarded = 0  # images that went through the backbone in this process
        self._buffers: dict[str, list[Tensor]] = {}
        self._gathered: dict[str, np.ndarray] | None = None

    # what the runner records about the model ----------------------------------------------------
    @property
    def backbone(self) -> nn.Module:
        return self.model.backbone

    @property
    def backbone_config(self) -> BackboneConfig:
        return self.model.backbone_config

    @property
    def poolings(self) -> list[str]:
        return self.model.poolings

    @property
    def adapter_file(self) -> str | None:
        return self.model.adapter_file

    @property
    def adapter_params(self) -> int:
        return self.model.adapter_params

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

    # steps --------------------------------------------------------------------------------------
    def _step(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        feats = self.model(batch["image"])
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
