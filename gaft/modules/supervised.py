"""Supervised PEFT baselines as a LightningModule (docs/method.md §10): adapter + affine head on hazard labels.

:class:`SupervisedAdaptation` is a frozen backbone with one adapter, patch tokens pooled into one vector,
an affine head (:class:`gaft.heads.probe.AffineProbe`) and binary focal loss; only the adapter and the
head train. Training it once per LOSO split, and evaluating its features like GAFT's, is the pipeline's
(:mod:`gaft.pipelines.supervised`, ``gaft supervised``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import torch
from torch import Tensor
from torch.optim.lr_scheduler import LambdaLR

from gaft.adapters.base import Adapter
from gaft.adapters.io import save_adapter
from gaft.backbone import BackboneConfig, attention_rollout
from gaft.heads.focal import focal_loss
from gaft.heads.pooling import POOLING_MODES, pool_features
from gaft.heads.probe import AffineProbe
from gaft.modules.losses import warmup_cosine


class SupervisedAdaptation(pl.LightningModule):
    """Adapter + affine head on a frozen ViT, trained end to end with focal loss on hazard labels.

    Args:
        backbone: the ViT (preset, weights file); built once and frozen.
        adapter: the adapter to train (a fresh, not yet injected one).
        pooling: how the head sees an image (``rollout``, ``mean`` or ``cls``; see :mod:`gaft.heads.pooling`).
        lr: AdamW learning rate (peak, after warm-up).
        weight_decay: AdamW weight decay of the adapter parameters.
        head_weight_decay: AdamW weight decay of the head's weights and bias.
        warmup_frac: fraction of the optimiser steps spent in linear warm-up (then cosine).
        min_lr_frac: learning rate at the end of the cosine, as a fraction of ``lr``.
        betas: AdamW betas.
        alpha: focal-loss weight of positives.
        gamma: focal-loss focusing exponent.
    """

    def __init__(
        self,
        backbone: BackboneConfig,
        adapter: Adapter,
        pooling: str = "rollout",
        lr: float = 5e-4,
        weight_decay: float = 0.01,
        head_weight_decay: float = 0.0,
        warmup_frac: float = 0.0,
        min_lr_frac: float = 0.0,
        betas: tuple[float, float] = (0.9, 0.999),
        alpha: float = 0.75,
        gamma: float = 2.0,
    ) -> None:
        super().__init__()
        if isinstance(backbone, Mapping):
            backbone = BackboneConfig(**backbone)
        if isinstance(adapter, Mapping):
            from gaft.adapters import ADAPTERS

            adapter = ADAPTERS.build(adapter)
        if not isinstance(adapter, Adapter):
            raise TypeError(f"adapter must be a gaft.adapters.base.Adapter, got {type(adapter).__name__}")
        SupervisedTraining(pooling, lr, weight_decay, head_weight_decay, warmup_frac, min_lr_frac, tuple(betas),
                           alpha, gamma)  # validates
        # the init arguments as plain config values, so load_from_checkpoint can rebuild the module
        self.save_hyperparameters({
            "backbone": asdict(backbone), "adapter": adapter.config(), "pooling": pooling, "lr": float(lr),
            "weight_decay": float(weight_decay), "head_weight_decay": float(head_weight_decay),
            "warmup_frac": float(warmup_frac), "min_lr_frac": float(min_lr_frac), "betas": [float(b) for b in betas],
            "alpha": float(alpha), "gamma": float(gamma),
        })
        self.backbone_config = backbone
        self.backbone = backbone.build()
        self.adapter = adapter.inject(self.backbone)
        self.head = AffineProbe(self.backbone.embed_dim)  # zero init: training starts at logit 0
        self.pooling = pooling
        self.lr, self.weight_decay, self.head_weight_decay = float(lr), float(weight_decay), float(head_weight_decay)
        self.warmup_frac, self.min_lr_frac, self.betas = float(warmup_frac), float(min_lr_frac), tuple(betas)
        self.alpha, self.gamma = float(alpha), float(gamma)

    def features(self, images: Tensor) -> Tensor:
        """Pooled features of normalised ``images`` [B, 3, S, S] → [B, D], differentiable."""
        need_rollout = self.pooling == "rollout"
        out = self.backbone(images, return_attention=need_rollout)
        a = None
        if need_rollout:
            a, _ = attention_rollout(out.attentions, out.num_prefix_tokens, self.backbone.grid_size, out_size=None)
        return pool_features(out.cls, out.patches, a, self.pooling)

    def forward(self, images: Tensor) -> Tensor:
        """Hazard logits of ``images`` [B, 3, S, S] → [B], float32 even under bf16 autocast."""
        features = self.features(images).float()
        with torch.autocast(device_type=features.device.type, enabled=False):  # the loss needs fp32 logits
            return self.head(features)

    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        logits = self(batch["image"])  # [B]
        loss = focal_loss(logits, batch["label"], alpha=self.alpha, gamma=self.gamma)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"non-finite supervised loss at step {self.global_step} "
                                     f"(epoch {self.current_epoch}, batch {batch_idx}): {loss.item()}")
        size = int(logits.shape[0])
        self.log("train/loss", loss.detach(), on_step=True, on_epoch=True, prog_bar=True, batch_size=size)
        self.log("train/lr", self.trainer.optimizers[0].param_groups[0]["lr"], on_step=True, on_epoch=False,
                 batch_size=size)
        return loss

    def configure_optimizers(self) -> dict[str, Any]:
        groups = [
            {"params": list(self.adapter.parameters()), "weight_decay": self.weight_decay},
            {"params": list(self.head.parameters()), "weight_decay": self.head_weight_decay},
        ]
        optimizer = torch.optim.AdamW(groups, lr=self.lr, betas=self.betas)
        total = max(1, int(self.trainer.estimated_stepping_batches))
        warmup = min(total, round(self.warmup_frac * total))
        schedule = partial(warmup_cosine, total_steps=total, warmup_steps=warmup, min_factor=self.min_lr_frac)
        return {"optimizer": optimizer,
                "lr_scheduler": {"scheduler": LambdaLR(optimizer, schedule), "interval": "step", "frequency": 1}}

    def export_adapter(self, path: str | Path, weights_sha256: str | None = None, **training: Any) -> Path:
        """Write the trained adapter alone (safetensors + JSON, :mod:`gaft.adapters.io`); the head is not kept."""
        facts = {"global_step": self.global_step, "epoch": self.current_epoch, **training}
        return save_adapter(path, self.adapter, self.backbone_config, weights_sha256=weights_sha256, training=facts)


@dataclass
class SupervisedTraining:
    """Training settings of :class:`SupervisedAdaptation` (defaults: docs/method.md §10; see its arguments)."""

    pooling: str = "rollout"
    lr: float = 5e-4
    weight_decay: float = 0.01
    head_weight_decay: float = 0.0
    warmup_frac: float = 0.0
    min_lr_frac: float = 0.0
    betas: tuple[float, float] = (0.9, 0.999)
    alpha: float = 0.75
    gamma: float = 2.0

    def __post_init__(self) -> None:
        if self.pooling not in POOLING_MODES:
            raise ValueError(f"training.pooling must be one of {', '.join(POOLING_MODES)}, got {self.pooling!r}")
        for key, ok, expected in (
            ("lr", self.lr > 0, "> 0"),
            ("weight_decay", self.weight_decay >= 0, ">= 0"),
            ("head_weight_decay", self.head_weight_decay >= 0, ">= 0"),
            ("warmup_frac", 0 <= self.warmup_frac < 1, "in [0, 1)"),
            ("min_lr_frac", 0 <= self.min_lr_frac <= 1, "in [0, 1]"),
            ("alpha", 0 <= self.alpha <= 1, "in [0, 1]"),
            ("gamma", self.gamma >= 0, ">= 0"),
        ):
            if not ok or not math.isfinite(getattr(self, key)):
                raise ValueError(f"training.{key} must be {expected}, got {getattr(self, key)!r}")



__all__ = ["SupervisedAdaptation", "SupervisedTraining"]
