"""The TensorBoard preview of a Stage 1 fit: RGB | M* | R of fixed validation frames, every N optimiser steps.

A callback, not part of the module: :class:`gaft.modules.stage1.GeoAnchoredAdaptation` adds it through
``configure_callbacks`` when ``preview_every_n_steps`` > 0 (so configs keep the two settings on the model),
and the module only provides ``rollout(images, out_size)``. The maps are drawn with matplotlib's viridis on
[0, 1], the colours of the Stage 1 evidence figure (:func:`gaft.evaluation.stage1_evidence.evidence_figure`).
"""

from __future__ import annotations

from typing import Any

import lightning.pytorch as pl
import numpy as np
import torch
from torch import Tensor

from gaft.data.preprocess import IMAGENET_MEAN, IMAGENET_STD


class RolloutPreview(pl.Callback):
    """Log the grid RGB | M* | R of ``frames`` validation frames every ``every_n_steps`` steps (rank 0).

    The frames come from the data module's ``preview_batch(n)``; nothing is logged without a TensorBoard
    logger (an ``add_image`` on the experiment) or without such frames.
    """

    def __init__(self, every_n_steps: int, frames: int = 4) -> None:
        if every_n_steps < 1 or frames < 1:
            raise ValueError(f"RolloutPreview needs every_n_steps >= 1 and frames >= 1, got {every_n_steps} and "
                             f"{frames}")
        self.every_n_steps, self.frames = int(every_n_steps), int(frames)
        self._batch: dict[str, Any] | None = None

    def on_train_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if trainer.is_global_zero and trainer.global_step == 0:
            self.log_preview(trainer, pl_module)  # the frozen model's rollout, the starting point

    def on_train_batch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule, outputs: Any, batch: Any,
                           batch_idx: int) -> None:
        if trainer.global_step % self.every_n_steps == 0 and trainer.is_global_zero:
            self.log_preview(trainer, pl_module)

    def log_preview(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        """Write the grid of the fixed validation frames to the TensorBoard logger (if any)."""
        experiment = getattr(trainer.logger, "experiment", None)
        if not hasattr(experiment, "add_image"):
            return
        if self._batch is None:
            datamodule = getattr(trainer, "datamodule", None)
            self._batch = datamodule.preview_batch(self.frames) if hasattr(datamodule, "preview_batch") else None
            if self._batch is None:
                return
        was_training = pl_module.training
        pl_module.eval()
        try:
            grid = preview_grid(pl_module, self._batch)
        finally:
            pl_module.train(was_training)
        experiment.add_image("preview/rgb|prior|rollout", grid, global_step=trainer.global_step)


@torch.no_grad()
def preview_grid(model, batch: dict[str, Any]) -> Tensor:
    """``[3, n·S, 3·S]`` float in [0, 1]: one row per frame, RGB | M* | R (upsampled) of ``model.rollout``."""
    device = model.device
    images = batch["image"].to(device)
    _, R = model.rollout(images, tuple(batch["prior"].shape[-2:]))
    mean = torch.as_tensor(IMAGENET_MEAN, dtype=torch.float32, device=device)[:, None, None]
    std = torch.as_tensor(IMAGENET_STD, dtype=torch.float32, device=device)[:, None, None]
    rgb = (images.float() * std + mean).clamp(0, 1)  # [n, 3, S, S]
    rows = torch.cat([rgb, colormap(batch["prior"].to(device)), colormap(R.float())], dim=3)  # [n, 3, S, 3S]
    return torch.cat(list(rows), dim=1).cpu()


def colormap(maps: Tensor) -> Tensor:
    """``[n, H, W]`` values in [0, 1] → ``[n, 3, H, W]`` viridis colours."""
    lut = torch.as_tensor(_viridis(), device=maps.device)  # [256, 3]
    index = (maps.clamp(0, 1) * 255).round().long()
    return lut[index].permute(0, 3, 1, 2)


_LUT: np.ndarray | None = None


def _viridis() -> np.ndarray:
    global _LUT
    if _LUT is None:
        from matplotlib import colormaps

        _LUT = colormaps["viridis"](np.linspace(0, 1, 256))[:, :3].astype(np.float32)
    return _LUT
