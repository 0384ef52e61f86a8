"""Callbacks of the Stage 1 module: adapter files beside checkpoints, and the Stage 1 evidence at the end of a fit."""

from __future__ import annotations

import json
import os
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


class Stage1Evidence(pl.Callback):
    """At the end of a fit, the Stage 1 evidence of the adapter Stage 2 will use, on the held-out sequences.

    Writes ``stage1_evidence.json`` (L_geo and corr(R, M*) with adapters off and on, L_KL; per frame and as
    means) and ``stage1_evidence.png`` (RGB | M* | R frozen | R adapted of the first ``frames`` validation
    frames) into the fit's log directory, beside ``checkpoints/`` (:mod:`gaft.modules.evidence`,
    :mod:`gaft.evaluation.stage1_evidence`). Rank 0 only; the module's weights are restored afterwards.

    Args:
        frames: frames the figure shows.
        max_frames: evaluate at most this many validation frames (``None``: all of them).
        adapter: ``best``: the adapter of the best checkpoint (``AdapterCheckpoint``'s ``best.adapter.safetensors``,
            what Stage 2 loads), or the weights at the end of the fit when there is none; ``last``: the
            weights at the end of the fit.
    """

    def __init__(self, frames: int = 4, max_frames: int | None = None, adapter: str = "best") -> None:
        if adapter not in ("best", "last"):
            raise ValueError(f"Stage1Evidence adapter must be 'best' or 'last', got {adapter!r}")
        if frames < 0 or (max_frames is not None and max_frames < 1):
            raise ValueError(f"Stage1Evidence needs frames >= 0 and max_frames >= 1 or null, got {frames} and "
                             f"{max_frames}")
        self.frames, self.max_frames, self.adapter = int(frames), max_frames, adapter

    def on_fit_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if not trainer.is_global_zero or trainer.sanity_checking:
            return
        self.write(trainer, pl_module)

    def out_dir(self, trainer: pl.Trainer) -> Path:
        """The log directory: the parent of the checkpoint folder, else the trainer's log dir."""
        checkpoint = trainer.checkpoint_callback
        if checkpoint is not None and getattr(checkpoint, "dirpath", None):
            return Path(checkpoint.dirpath).parent
        return Path(trainer.log_dir or trainer.default_root_dir)

    def _best_adapter(self, trainer: pl.Trainer) -> Path | None:
        checkpoint = trainer.checkpoint_callback
        best = getattr(checkpoint, "best_model_path", "") if checkpoint is not None else ""
        path = adapter_path(best) if best else None
        return path if path is not None and path.is_file() else None

    def write(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> Path:
        """Compute the evidence and write both files; returns the JSON file's path."""
        from safetensors.torch import load_file

        from gaft.adapters.io import backbone_record
        from gaft.evaluation.stage1_evidence import EVIDENCE_FIGURE, EVIDENCE_FILE
        from gaft.io import atomic_write
        from gaft.modules.evidence import collect_evidence, evidence_figure, evidence_record

        datamodule = trainer.datamodule
        loader = datamodule.val_dataloader() if datamodule is not None else []
        held_out = bool(loader)  # ForEntDataModule serves [] without held-out sequences (val_frac 0)
        best = self._best_adapter(trainer) if self.adapter == "best" else None
        saved = {k: v.clone() for k, v in pl_module.adapter.state_dict().items()} if best is not None else None
        try:
            if best is not None:
                device = next(iter(pl_module.adapter.parameters())).device
                pl_module.adapter.load_state_dict({k: v.to(device) for k, v in load_file(str(best)).items()})
            evidence = collect_evidence(pl_module, loader, self.frames, self.max_frames)
        finally:
            if saved is not None:
                pl_module.adapter.load_state_dict(saved)
        config = pl_module.backbone_config
        facts = {
            "split": "validation: held-out traversal sequences" if held_out else "none: no held-out sequences "
                     "(val_frac 0), nothing evaluated",
            "adapter_weights": best.name if best is not None else "end of fit",
            "epoch": int(trainer.current_epoch), "global_step": int(trainer.global_step),
            "seed": int(os.environ["PL_GLOBAL_SEED"]) if os.environ.get("PL_GLOBAL_SEED") else None,
            "adapter": pl_module.adapter_spec,
            "adapter_parameters": int(pl_module.adapter.num_parameters()),
            "backbone": backbone_record(config, pl_module.weights_sha256),
            "random_init": config.weights is None,
            "figure": EVIDENCE_FIGURE if evidence.figure else None,
        }  # fmt: skip
        out = self.out_dir(trainer)
        record = evidence_record(evidence, pl_module.beta_kl, **facts)
        atomic_write(out / EVIDENCE_FILE, json.dumps(record, indent=1, allow_nan=False) + "\n")
        weights = "random init" if config.weights is None else Path(config.weights).name
        png = evidence_figure(evidence, title=f"{'/'.join(out.parts[-3:])}: {facts['adapter_weights']}, backbone "
                                              f"{config.name} ({weights}); held-out frames")
        if png is not None:
            atomic_write(out / EVIDENCE_FIGURE, png)
        return out / EVIDENCE_FILE
