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
    Stage 2 loads (:func:`gaft.adapters.io.load_adapter`). After each of the hooks in which
    ``ModelCheckpoint`` saves, every checkpoint file it keeps (``best_k_models``, ``best_model_path``,
    ``last_model_path``) that was written since the last look gets its adapter written from the module's
    current weights — the weights that checkpoint holds, since both happen in the same hook. Adapter files
    whose checkpoint Lightning removed go too. The module must provide ``export_adapter(path, **facts)``.
    """

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._seen: dict[str, int] = {}  # checkpoint path → mtime_ns when its adapter was last brought up to date

    def setup(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        super().setup(trainer, pl_module, stage)
        # checkpoints already there (a resumed fit) keep the adapters written with them
        self._seen = {str(p): p.stat().st_mtime_ns for p in self._kept(check=False)}

    def on_train_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        super().on_train_epoch_end(trainer, pl_module)
        self._sync(trainer, pl_module)

    def on_validation_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        super().on_validation_end(trainer, pl_module)
        self._sync(trainer, pl_module)

    def _kept(self, check: bool = True) -> list[Path]:
        paths = [*self.best_k_models, self.best_model_path, self.last_model_path]
        if not check and self.dirpath is not None and Path(self.dirpath).is_dir():
            paths += [str(p) for p in Path(self.dirpath).glob("*.ckpt")]
        return sorted({Path(p) for p in paths if p and Path(p).is_file()})

    def _sync(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if not trainer.is_global_zero or not hasattr(pl_module, "export_adapter"):
            return
        if getattr(pl_module, "geo_steps", 1) == 0:
            return  # no step of this run had a loss term to learn from: no adapter to hand to Stage 2
        for path in self._kept():
            stamp = path.stat().st_mtime_ns
            if self._seen.get(str(path)) == stamp:
                continue
            facts = {"checkpoint": path.name}
            if self.monitor and self.monitor in trainer.callback_metrics:
                facts[self.monitor] = float(trainer.callback_metrics[self.monitor])
            pl_module.export_adapter(adapter_path(path), **facts)
            self._seen[str(path)] = stamp
        if self.dirpath is not None:
            for adapter in Path(self.dirpath).glob(f"*{ADAPTER_SUFFIX}"):
                checkpoint = adapter.with_name(adapter.name.removesuffix(ADAPTER_SUFFIX) + ".ckpt")
                if not checkpoint.exists():  # Lightning removed it (a better one replaced it)
                    adapter.unlink(missing_ok=True)
                    adapter.with_suffix(".json").unlink(missing_ok=True)
