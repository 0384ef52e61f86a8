"""Callbacks of the Stage 1 module."""

from __future__ import annotations

from pathlib import Path

import lightning.pytorch as pl
from lightning.pytorch.callbacks import ModelCheckpoint

ADAPTER_SUFFIX = ".adapter.safetensors"


def adapter_path(checkpoint_path: str | Path) -> Path:
    """``DIR/best.ckpt`` → ``DIR/best.adapter.safetensors`` (its JSON record: ``DIR/best.adapter.json``)."""
    path = Path(checkpoint_path)
    return path.with_name(path.stem + ADAPTER_SUFFIX)


class AdapterCheckpoint(ModelCheckpoint):
    """``ModelCheckpoint`` that also writes the adapter alone beside every checkpoint it keeps.

    Lightning's ``.ckpt`` is for resuming; ``NAME.adapter.safetensors`` + ``NAME.adapter.json`` is what
    Stage 2 loads (:func:`gaft.adapters.io.load_adapter`). When Lightning removes a checkpoint (a
    better one replaced it), its adapter files go too. The module must provide ``export_adapter(path)``.
    """

    def _save_checkpoint(self, trainer: pl.Trainer, filepath: str) -> None:
        super()._save_checkpoint(trainer, filepath)
        module = trainer.lightning_module
        if trainer.is_global_zero and hasattr(module, "export_adapter"):
            facts = {"checkpoint": Path(filepath).name}
            if self.monitor and self.monitor in trainer.callback_metrics:
                facts[self.monitor] = float(trainer.callback_metrics[self.monitor])
            module.export_adapter(adapter_path(filepath), **facts)

    def _remove_checkpoint(self, trainer: pl.Trainer, filepath: str) -> None:
        super()._remove_checkpoint(trainer, filepath)
        if trainer.is_global_zero:
            target = adapter_path(filepath)
            for path in (target, target.with_suffix(".json")):
                path.unlink(missing_ok=True)
