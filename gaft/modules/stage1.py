"""Stage 1, geo-anchored adaptation (docs/method.md §8): LoRA-style adapters trained so that the rollout R matches M*.

L = L_geo + β_kl·L_KL. The frozen reference is the same backbone with its adapters switched off, run
under ``no_grad`` with fused attention; the adapted pass returns the per-block attention for the
rollout. Only adapter parameters are optimised (AdamW, linear warm-up then cosine). Every default
of the paper lives in ``configs/gaft/*.yaml``, not here.

Lightning checkpoints hold only the adapter parameters (plus the optimiser and loop state) and the
sha256 of the backbone's weights; resuming rebuilds the backbone from its config and refuses other
weights. :class:`gaft.modules.callbacks.AdapterCheckpoint` writes the adapter beside each checkpoint
as safetensors + JSON for Stage 2.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from collections.abc import Mapping
from dataclasses import asdict
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import torch
from lightning.pytorch.utilities import rank_zero_info
from torch import Tensor

from gaft.adapters.base import Adapter, AdapterByName
from gaft.adapters.io import backbone_record, save_adapter
from gaft.backbone import BackboneConfig, attention_rollout
from gaft.errors import UserError
from gaft.modules.losses import adamw_warmup_cosine, geo_loss, kl_loss, stage1_loss

log = logging.getLogger(__name__)


class NonFiniteLossError(UserError, FloatingPointError):
    """The Stage 1 loss became NaN or infinite; the message names the step and the batch's frames."""


class NothingToLearnError(UserError, RuntimeError):
    """A training epoch in which no frame had a valid prior: L_geo never had a term, the fit would anchor nothing."""


class GeoAnchoredAdaptation(pl.LightningModule):
    """Geo-anchored adaptation of a frozen ViT (paper Eqs. 3-5).

    Args:
        backbone: the ViT (preset, weights file, size overrides); built once, frozen.
        adapter: the adapter to train, e.g. ``class_path: gaft.adapters.LoRAQKVMLP`` with ``init_args``.
        beta_kl: weight of L_KL.
        lr: AdamW learning rate (peak, after warm-up).
        weight_decay: AdamW weight decay (adapter parameters are the only ones optimised).
        warmup_frac: fraction of the optimiser steps spent in linear warm-up.
        min_lr_frac: learning rate at the end of the cosine, as a fraction of ``lr``.
        betas: AdamW betas.
        preview_every_n_steps: every N optimiser steps, log the image grid RGB | M* | R of a fixed set of
            validation frames to TensorBoard (0: never).
        preview_frames: how many frames the grid shows.
        ablation: the Table 3 row this fit is, ``{group: beta_kl, setting: "0.01"}`` (set by
            ``configs/ablations/*.yaml``); recorded in every adapter file, so that Stage 2 reads the row from the
            adapter instead of ``--model.group``/``--model.setting`` flags.
    """

    def __init__(
        self,
        backbone: BackboneConfig,
        adapter: Adapter | AdapterByName,
        beta_kl: float,
        lr: float,
        weight_decay: float,
        warmup_frac: float,
        min_lr_frac: float = 0.0,
        betas: tuple[float, float] = (0.9, 0.999),
        preview_every_n_steps: int = 0,
        preview_frames: int = 4,
        ablation: dict[str, Any] | None = None,
    ) -> None:
        super().__init__()
        backbone, adapter = _backbone_config(backbone), _adapter(adapter)
        for key, value, ok, expected in (
            ("beta_kl", beta_kl, beta_kl >= 0, ">= 0"),
            ("lr", lr, lr > 0, "> 0"),
            ("weight_decay", weight_decay, weight_decay >= 0, ">= 0"),
            ("warmup_frac", warmup_frac, 0 <= warmup_frac < 1, "in [0, 1)"),
            ("min_lr_frac", min_lr_frac, 0 <= min_lr_frac <= 1, "in [0, 1]"),
            ("preview_every_n_steps", preview_every_n_steps, preview_every_n_steps >= 0, ">= 0"),
        ):
            if not ok or (isinstance(value, float) and not math.isfinite(value)):
                raise ValueError(f"model.{key} must be {expected}, got {value!r}")
        # The init arguments as plain config values (the adapter as class_path + init_args), and the class in
        # LightningCLI's "_class_path" key: load_from_checkpoint rebuilds this module from them, and LightningCLI
        # reads them back as the model config of a resumed fit.
        self.save_hyperparameters({
            "_class_path": f"{type(self).__module__}.{type(self).__qualname__}",
            "backbone": asdict(backbone), "adapter": adapter.config(), "beta_kl": float(beta_kl), "lr": float(lr),
            "weight_decay": float(weight_decay), "warmup_frac": float(warmup_frac), "min_lr_frac": float(min_lr_frac),
            "betas": [float(b) for b in betas], "preview_every_n_steps": int(preview_every_n_steps),
            "preview_frames": int(preview_frames), "ablation": _ablation(ablation),
        })
        self.backbone_config = backbone
        self.backbone = backbone.build()
        self.adapter = adapter.inject(self.backbone)
        self.adapter_spec = adapter.config()
        self.beta_kl, self.lr, self.weight_decay = float(beta_kl), float(lr), float(weight_decay)
        self.warmup_frac, self.min_lr_frac, self.betas = float(warmup_frac), float(min_lr_frac), tuple(betas)
        self.preview_every_n_steps, self.preview_frames = int(preview_every_n_steps), int(preview_frames)
        self.ablation = _ablation(ablation)
        self.strict_loading = False  # checkpoints hold the adapter only: the frozen backbone comes from its config
        self._excluded: Counter[str] = Counter()
        self._first_excluded: dict[str, str] = {}  # reason → why its first frame was left out (file, line)
        self._seen = 0
        self.geo_steps = 0  # training steps of this run whose batch had a frame with a valid prior

    # identity ---------------------------------------------------------------------------------
    @property
    def weights_sha256(self) -> str:
        """sha256 of the backbone's weights file (of its config for a random init); see :func:`gaft.io.file_sha256`."""
        return self.backbone_config.weights_hash()

    # losses -----------------------------------------------------------------------------------
    def rollout(self, images: Tensor, out_size: tuple[int, int]) -> tuple[Tensor, Tensor]:
        """Adapted pass with attention: ``(cls [B, D], R [B, *out_size])``."""
        out = self.backbone(images, return_attention=True)
        _, R = attention_rollout(out.attentions, out.num_prefix_tokens, self.backbone.grid_size, out_size=out_size)
        return out.cls, R

    def compute_losses(self, batch: dict[str, Any]) -> dict[str, Tensor]:
        """``loss``, ``loss_geo``, ``loss_kl``, ``geo_images`` of a batch, and ``R [B, H, W]``.

        Frames with ``ok = False`` (failed prior, unreadable files) are left out of L_geo (docs/method.md §4);
        L_KL needs only the image, so it leaves out just the frames whose files could not be read
        (``has_image = False``).
        """
        images, prior = batch["image"], batch["prior"]  # [B, 3, S, S], [B, S, S]
        ok = batch["ok"].to(torch.bool)  # [B]
        valid = batch["valid"] * ok[:, None, None]
        with torch.no_grad(), self.adapter.disabled():
            z_frozen = self.backbone(images).cls  # [B, D], fused attention
        z_adapt, R = self.rollout(images, tuple(prior.shape[-2:]))
        loss_geo, geo_images = geo_loss(R, prior, valid)
        loss_kl = kl_loss(z_frozen, z_adapt, batch["has_image"].to(torch.bool))
        return {"loss": stage1_loss(loss_geo, loss_kl, self.beta_kl), "loss_geo": loss_geo, "loss_kl": loss_kl,
                "geo_images": geo_images, "R": R}

    def _check_finite(self, losses: dict[str, Tensor], batch: dict[str, Any], batch_idx: int) -> None:
        finite = bool(torch.isfinite(losses["loss"]).item())
        if self._trainer is not None:  # every rank stops together, so none waits forever in an all-reduce
            finite = self.trainer.strategy.reduce_boolean_decision(finite, all=True)
        if not finite:
            values = ", ".join(f"{k}={losses[k].item():.6g}" for k in ("loss", "loss_geo", "loss_kl"))
            frames = ", ".join(map(str, batch.get("frame_id", []))) or "unknown"
            where = f"step {self.global_step} (epoch {self.current_epoch}, batch {batch_idx}"
            where += f", rank {self.global_rank})" if self._trainer is not None and self.trainer.world_size > 1 else ")"
            raise NonFiniteLossError(f"non-finite Stage 1 loss at {where}: {values}; frames of the batch: {frames}")

    def _log_losses(self, stage: str, losses: dict[str, Tensor], batch_size: int) -> None:
        for key in ("loss", "loss_geo", "loss_kl"):
            self.log(f"{stage}/{key}", losses[key].detach(), on_step=stage == "train", on_epoch=True,
                     prog_bar=key == "loss", sync_dist=True, batch_size=batch_size)

    def training_step(self, batch: dict[str, Any], batch_idx: int) -> Tensor:
        losses = self.compute_losses(batch)
        self._check_finite(losses, batch, batch_idx)
        size = len(batch["ok"])
        self._log_losses("train", losses, size)
        self.log("train/lr", self.trainer.optimizers[0].param_groups[0]["lr"], on_step=True, on_epoch=False,
                 batch_size=size)
        self._count_excluded(batch)
        return losses["loss"]

    def validation_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        losses = self.compute_losses(batch)
        self._log_losses("val", losses, len(batch["ok"]))

    def on_validation_epoch_end(self) -> None:
        if "val/loss" in self.trainer.callback_metrics and not self.trainer.sanity_checking:
            self.log("hp_metric", self.trainer.callback_metrics["val/loss"], sync_dist=True)

    # frames left out --------------------------------------------------------------------------
    def _count_excluded(self, batch: dict[str, Any]) -> None:
        ok = batch["ok"].to(torch.bool)
        self._seen += len(ok)
        if bool(ok.any()):
            self.geo_steps += 1
        self._excluded.update(reason for reason, good in zip(batch["reason"], ok.tolist()) if not good)
        for reason, detail, good in zip(batch["reason"], batch.get("detail") or batch["frame_id"], ok.tolist()):
            if not good:
                self._first_excluded.setdefault(reason, detail)  # named in the message when no frame is left
        self.log("train/excluded_frames", float((~ok).sum()), on_step=False, on_epoch=True, reduce_fx="sum",
                 sync_dist=True, batch_size=len(ok))

    def on_train_epoch_end(self) -> None:
        used = self._seen - sum(self._excluded.values())
        if self._trainer is not None:  # every rank decides alike
            used = int(self.trainer.strategy.reduce(torch.tensor(float(used), device=self.device), reduce_op="sum"))
        if used == 0:
            reasons = ", ".join(f"{k}: {v}" + (f" (first: {self._first_excluded[k]})" if self._first_excluded.get(k)
                                                else "") for k, v in sorted(self._excluded.items())) or "none recorded"
            raise NothingToLearnError(
                f"epoch {self.current_epoch}: every training frame was left out of L_geo (reasons: {reasons}); "
                "the fit would anchor nothing and no adapter is written. Check the traversal set with "
                "'gaft data check ROOT' (a depth_scale that turns millimetres into kilometres, a camera.json of "
                "another camera, or depth maps without ground in the bottom rows make RANSAC fail)")
        if self._excluded:
            reasons = ", ".join(f"{k}: {v}" for k, v in sorted(self._excluded.items()))
            rank_zero_info(f"epoch {self.current_epoch}: {sum(self._excluded.values())} of {self._seen} training "
                           f"frames excluded from the loss on rank {self.global_rank} ({reasons})")
        self._excluded, self._seen = Counter(), 0

    # optimisation -----------------------------------------------------------------------------
    def configure_optimizers(self) -> dict[str, Any]:
        return adamw_warmup_cosine(list(self.adapter.parameters()), self.trainer.estimated_stepping_batches,
                                   lr=self.lr, weight_decay=self.weight_decay, betas=self.betas,
                                   warmup_frac=self.warmup_frac, min_lr_frac=self.min_lr_frac)

    def on_fit_start(self) -> None:
        datamodule = getattr(self.trainer, "datamodule", None)
        size = getattr(datamodule, "size", None)
        if size is not None and size != self.backbone.img_size:
            raise ValueError(f"data.size ({size}) differs from model.backbone.img_size ({self.backbone.img_size}); "
                             "set them equal")
        frozen = sum(p.numel() for p in self.backbone.parameters() if not p.requires_grad)
        rank_zero_info(f"Stage 1: {self.adapter_spec.get('name') or self.adapter_spec.get('class_path')} "
                       f"with {self.adapter.num_parameters():,} trainable parameters on {self.backbone_config.name} "
                       f"({frozen:,} frozen); beta_kl={self.beta_kl:g}, lr={self.lr:g}")

    # checkpoints ------------------------------------------------------------------------------
    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        # the frozen backbone is rebuilt from its config on resume; the hash guarantees it is the same
        own = {name for name, _ in self.adapter.named_parameters()}
        checkpoint["state_dict"] = {k: v for k, v in checkpoint["state_dict"].items()
                                    if k.removeprefix("backbone.") in own}
        checkpoint.setdefault("gaft", {}).update(
            backbone=backbone_record(self.backbone_config, self.weights_sha256), adapter=self.adapter_spec,
            adapter_parameters=int(self.adapter.num_parameters()), geo_steps=self.geo_steps)

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        saved = checkpoint.get("gaft")
        if saved is None:
            raise ValueError("checkpoint was not written by GeoAnchoredAdaptation (no 'gaft' record)")
        from gaft.adapters.io import check_adapter_record

        check_adapter_record({"backbone": saved["backbone"], "adapter": saved["adapter"]}, self.backbone_config,
                             self.adapter_spec, source="checkpoint", weights_sha256=self.weights_sha256)
        self.geo_steps = int(saved.get("geo_steps", 1))
        own = {f"backbone.{name}" for name, _ in self.adapter.named_parameters()}
        keys = set(checkpoint["state_dict"])
        if keys != own:
            raise ValueError(f"checkpoint adapter parameters differ: missing {sorted(own - keys)[:5] or 'none'}, "
                             f"unexpected {sorted(keys - own)[:5] or 'none'}")

    def export_adapter(self, path: str | Path, **training: Any) -> Path:
        """Write the adapter alone (safetensors + JSON) for Stage 2; see :mod:`gaft.adapters.io`."""
        facts = {"global_step": self.global_step, "epoch": self.current_epoch, **training}
        if self.ablation is not None:
            facts["ablation"] = self.ablation  # read back by gaft.pipelines.hazard.recorded_ablation
        return save_adapter(path, self.adapter, self.backbone_config, weights_sha256=self.weights_sha256,
                            training=facts)

    # TensorBoard image grid -------------------------------------------------------------------
    def configure_callbacks(self) -> list[pl.Callback]:
        """The preview grid RGB | M* | R every ``preview_every_n_steps`` steps (:mod:`gaft.modules.preview`)."""
        if not self.preview_every_n_steps:
            return []
        from gaft.modules.preview import RolloutPreview

        return [RolloutPreview(self.preview_every_n_steps, self.preview_frames)]


def _ablation(value: Mapping[str, Any] | None) -> dict[str, str] | None:
    """``{"group", "setting"}`` as strings (how Table 3 keys a row), or None; anything else is refused."""
    if value is None:
        return None
    if not isinstance(value, Mapping) or set(value) != {"group", "setting"} or None in value.values():
        raise ValueError(f"model.ablation must be {{group: NAME, setting: VALUE}} (a Table 3 row), got {value!r}")
    return {"group": str(value["group"]), "setting": str(value["setting"])}


def _backbone_config(value: BackboneConfig | Mapping[str, Any]) -> BackboneConfig:
    if isinstance(value, BackboneConfig):
        return value
    if isinstance(value, Mapping):
        return BackboneConfig(**value)
    raise TypeError(f"backbone must be a gaft.backbone.BackboneConfig or its fields, got {type(value).__name__}")


def _adapter(value: Adapter | Mapping[str, Any]) -> Adapter:
    if isinstance(value, Adapter):
        return value
    if isinstance(value, Mapping):
        from gaft.adapters import ADAPTERS

        return ADAPTERS.build(value)
    raise TypeError(f"adapter must be a gaft.adapters.base.Adapter (class_path + init_args), got "
                    f"{type(value).__name__}")
