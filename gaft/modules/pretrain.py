"""Backbone pretraining without hazard labels (docs/method.md §16): a thin LightningModule over pure torch.

The student is gaft's own :class:`gaft.backbone.VisionTransformer` in the DINOv2 layout (a preset such
as ``compact_xs14``), trained whole, so that its weights file loads wherever ``--model.backbone.weights``
is accepted and adapters, rollout, export and detect work on it unchanged. Objectives:

- ``geometry``: a linear head on the patch tokens regresses per-patch inverse depth, surface normal and
  height above the RANSAC ground plane (:mod:`gaft.priors.targets`, :func:`gaft.heads.pretrain.geometry_loss`);
- ``distill``: a frozen teacher (a DINOv2 weights file) gives CLS and patch tokens at the same image
  size; linear maps take the student's to the teacher's width (:func:`gaft.heads.pretrain.distill_loss`);
- ``geometry+distill``: the sum (``distill_weight`` on the second).

Heads are dropped after training (:meth:`BackbonePretraining.backbone_state`). Augmentation (horizontal
flip, with the normal's x component negated; brightness, contrast and saturation jitter) is drawn from a
generator seeded by the global step, so a resumed run repeats it. The teacher is not a registered
submodule: checkpoints hold the student, the heads and the optimiser only.
"""

from __future__ import annotations

import warnings
from typing import Any, Literal

import lightning.pytorch as pl
import torch
from lightning.pytorch.callbacks import Callback
from torch import Tensor

from gaft.backbone import BackboneConfig, RandomInitWarning, build_backbone
from gaft.data.preprocess import IMAGENET_MEAN, IMAGENET_STD
from gaft.errors import UserError
from gaft.heads.pretrain import DistillHead, GeometryHead, distill_loss, geometry_loss, prediction_grid
from gaft.io import file_sha256
from gaft.modules.losses import adamw_warmup_cosine

OBJECTIVES = ("geometry", "distill", "geometry+distill")


class PretrainSettingsError(UserError, ValueError):
    """An objective without what it needs (a teacher for distillation), or a teacher that does not fit."""


def augment(images: Tensor, targets: Tensor, masks: Tensor, generator: torch.Generator, flip: bool,
            jitter: float, tint: float = 0.0) -> tuple[Tensor, Tensor, Tensor]:
    """uint8 images [B, S, S, 3] → float [B, 3, S, S] in [0, 1], flipped and jittered per image; targets follow.

    Brightness b and contrast c are one affine map per image, x·b·c + mean(x)·b·(1 − c) (contrast about the
    brightened image's mean), then saturation about the grey value; ``tint`` scales each colour channel by
    its own factor (a recording session's white balance); flips happen on the uint8 image.
    """
    x = images.permute(0, 3, 1, 2)
    B = x.shape[0]
    if flip:
        mirror = (torch.rand(B, generator=generator) < 0.5)[:, None, None, None]
        x = torch.where(mirror, x.flip(-1), x)
        flipped = targets.flip(-1)
        flipped[:, 1] = -flipped[:, 1]  # the normal's x component
        targets = torch.where(mirror, flipped, targets)
        masks = torch.where(mirror, masks.flip(-1), masks)
    x = x.float().div_(255.0)
    if jitter > 0:
        f = 1.0 + jitter * (2.0 * torch.rand(B, 3, generator=generator) - 1.0)  # brightness, contrast, saturation
        b, c, sat = (f[:, k, None, None, None] for k in range(3))
        mean = x.mean(dim=(1, 2, 3), keepdim=True)
        x = x.mul_(b * c).add_(mean * b * (1.0 - c))
        grey = x.mean(dim=1, keepdim=True)
        x = x.sub_(grey).mul_(sat).add_(grey).clamp_(0.0, 1.0)
    if tint > 0:
        gains = 1.0 + tint * (2.0 * torch.rand(B, 3, generator=generator) - 1.0)  # [B, 3]
        x = x.mul_(gains[:, :, None, None]).clamp_(0.0, 1.0)
    return x, targets, masks


def normalise(x: Tensor) -> Tensor:
    """[B, 3, S, S] in [0, 1] → ImageNet-normalised, as every gaft loader serves images."""
    mean = torch.as_tensor(IMAGENET_MEAN, device=x.device).view(1, 3, 1, 1)
    std = torch.as_tensor(IMAGENET_STD, device=x.device).view(1, 3, 1, 1)
    return (x - mean) / std


class BackbonePretraining(pl.LightningModule):
    """Pretrain a compact ViT on geometry targets and/or a teacher's tokens (see the module docstring).

    Args:
        backbone: the student: preset (``compact_xs14``, ``compact_s14``, ...), image size, seed of its init.
        objective: ``geometry``, ``distill`` or ``geometry+distill``.
        teacher: DINOv2 weights file (any format of :mod:`gaft.backbone.weights`); needed by ``distill``.
        teacher_name: the teacher's preset (``dinov2_vits14``, ...).
        distill_weight: weight of the distillation loss.
        lr, weight_decay, betas: AdamW; warmup_frac, min_lr_frac: the warm-up and cosine schedule.
        flip, jitter, tint: augmentation (``jitter``: ± fraction of brightness, contrast and saturation;
            ``tint``: ± fraction of each colour channel's gain).
        preview_every_n_steps, preview_frames: the TensorBoard prediction grid (0: none).
    """

    def __init__(self, backbone: BackboneConfig, objective: Literal["geometry", "distill", "geometry+distill"] =
                 "geometry", teacher: str | None = None, teacher_name: str = "dinov2_vits14",
                 distill_weight: float = 1.0, lr: float = 1.0e-3, weight_decay: float = 0.05,
                 betas: tuple[float, float] = (0.9, 0.999), warmup_frac: float = 0.05, min_lr_frac: float = 0.05,
                 flip: bool = True, jitter: float = 0.2, tint: float = 0.0, preview_every_n_steps: int = 100,
                 preview_frames: int = 4) -> None:
        super().__init__()
        if objective not in OBJECTIVES:
            raise PretrainSettingsError(f"objective {objective!r}: expected one of {', '.join(OBJECTIVES)}")
        if "distill" in objective and teacher is None:
            raise PretrainSettingsError(f"objective {objective!r} needs a teacher: --teacher WEIGHTS (a DINOv2 file)")
        self.backbone_config = backbone
        self.objective, self.teacher_path, self.teacher_name = objective, teacher, teacher_name
        self.distill_weight, self.lr, self.weight_decay = float(distill_weight), float(lr), float(weight_decay)
        self.betas, self.warmup_frac, self.min_lr_frac = tuple(betas), float(warmup_frac), float(min_lr_frac)
        self.flip, self.jitter, self.tint = bool(flip), float(jitter), float(tint)
        self.preview_every_n_steps, self.preview_frames = int(preview_every_n_steps), int(preview_frames)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RandomInitWarning)  # a student starts random by design
            self.backbone = backbone.build()
        dim = self.backbone.embed_dim
        self.geometry_head = GeometryHead(dim) if "geometry" in objective else None
        self.distill_head = None
        self._teacher = None
        if teacher is not None and "distill" in objective:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RandomInitWarning)
                t = build_backbone(teacher_name, teacher, img_size=backbone.img_size)
            if t.patch_size != self.backbone.patch_size:
                raise PretrainSettingsError(f"teacher {teacher}: patch size {t.patch_size}, the student's is "
                                            f"{self.backbone.patch_size}; their patch grids must match")
            object.__setattr__(self, "_teacher", t.eval().requires_grad_(False))  # not a submodule: not checkpointed
            self.distill_head = DistillHead(dim, t.embed_dim)

    # the losses -------------------------------------------------------------------------------
    def losses(self, x: Tensor, targets: Tensor, masks: Tensor) -> dict[str, Tensor]:
        """Every term on images ``x`` [B, 3, S, S] in [0, 1]; ``loss`` is what is optimised."""
        images = normalise(x)
        out = self.backbone(images)
        terms: dict[str, Tensor] = {}
        loss = x.new_zeros(())
        if self.geometry_head is not None:
            pred = self.geometry_head(out.patches, self.backbone.grid_size)
            terms.update(geometry_loss(pred, targets, masks))
            loss = loss + terms["geometry"]
        if self.distill_head is not None:
            teacher = self._teacher.to(x.device)
            with torch.no_grad():
                t = teacher(images)
            s_cls, s_patches = self.distill_head(out.cls, out.patches)
            terms.update(distill_loss(s_cls, s_patches, t.cls, t.patches))
            loss = loss + self.distill_weight * terms["distill"]
        terms["loss"] = loss
        return terms

    def training_step(self, batch: dict[str, Any], batch_idx: int) -> Tensor:
        generator = torch.Generator().manual_seed(int(self.global_step))
        x, targets, masks = augment(batch["image"], batch["targets"], batch["masks"], generator, self.flip, self.jitter,
                                    self.tint)
        terms = self.losses(x.to(self.device), targets, masks)
        if not torch.isfinite(terms["loss"]):
            raise FloatingPointError(f"pretraining loss is {terms['loss'].item()} at step {self.global_step}")
        self.log("train/loss", terms["loss"], prog_bar=True, batch_size=len(x))
        for key, value in terms.items():
            if key != "loss":
                self.log(f"train/{key}", value, batch_size=len(x))
        return terms["loss"]

    def validation_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        x = batch["image"].permute(0, 3, 1, 2).float() / 255.0
        terms = self.losses(x, batch["targets"], batch["masks"])
        for key, value in terms.items():
            self.log(f"val/{key}", value, prog_bar=key == "loss", batch_size=len(x))

    def configure_optimizers(self) -> dict[str, Any]:
        return adamw_warmup_cosine(self.parameters(), self.trainer.estimated_stepping_batches, lr=self.lr,
                                   weight_decay=self.weight_decay, betas=self.betas, warmup_frac=self.warmup_frac,
                                   min_lr_frac=self.min_lr_frac)

    def on_fit_start(self) -> None:
        datamodule = getattr(self.trainer, "datamodule", None)
        size, patch = getattr(datamodule, "size", None), getattr(datamodule, "patch", None)
        if size is not None and (size != self.backbone.img_size or patch != self.backbone.patch_size):
            raise PretrainSettingsError(f"data.size {size} / data.patch {patch} differ from the backbone's img_size "
                                        f"{self.backbone.img_size} / patch {self.backbone.patch_size}; set them equal")

    # what leaves the run ----------------------------------------------------------------------
    def backbone_state(self) -> dict[str, Tensor]:
        """The student's state dict in the DINOv2 release layout (heads dropped), contiguous CPU tensors."""
        return {k: v.detach().cpu().contiguous() for k, v in self.backbone.state_dict().items()}

    def teacher_record(self) -> dict[str, Any] | None:
        if self.teacher_path is None or self.distill_head is None:
            return None
        return {"name": self.teacher_name, "weights": str(self.teacher_path),
                "sha256": file_sha256(self.teacher_path)}


class PredictionGrid(Callback):
    """Every ``preview_every_n_steps`` optimiser steps: RGB | inverse depth | height, target beside prediction."""

    def on_train_batch_end(self, trainer: pl.Trainer, pl_module: BackbonePretraining, outputs, batch,
                           batch_idx: int) -> None:
        every = pl_module.preview_every_n_steps
        if not every or pl_module.geometry_head is None or trainer.global_step % every or not trainer.is_global_zero:
            return
        experiment = getattr(trainer.logger, "experiment", None)
        preview = getattr(trainer.datamodule, "preview_batch", lambda n: None)(pl_module.preview_frames)
        if experiment is None or not hasattr(experiment, "add_image") or preview is None:
            return
        was_training = pl_module.training
        pl_module.eval()
        with torch.no_grad():
            x = preview["image"].permute(0, 3, 1, 2).float().to(pl_module.device) / 255.0
            out = pl_module.backbone(normalise(x))
            pred = pl_module.geometry_head(out.patches, pl_module.backbone.grid_size).cpu()
        pl_module.train(was_training)
        grid = prediction_grid(x.cpu(), pred, preview["targets"], preview["masks"])
        experiment.add_image("pretrain/prediction", grid, trainer.global_step)


__all__ = ["OBJECTIVES", "BackbonePretraining", "PredictionGrid", "PretrainSettingsError", "augment", "normalise"]
