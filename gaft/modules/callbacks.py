"""Callbacks of the Stage 1 module: adapter files beside checkpoints, and the Stage 1 evidence at the end of a fit."""

from __future__ import annotations

import json
import os
from contextlib import contextmanager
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
    Stage 2 loads (:func:`gaft.adapters.io.load_adapter`). The adapter files of a checkpoint are written from
    the module's weights just *before* the checkpoint itself, in the same save, so a checkpoint on disk always
    has its adapter beside it; adapter files whose checkpoint Lightning removes go with it. The module must
    provide ``export_adapter(path, **facts)``.

    A kill between the two writes leaves an adapter one step ahead of its checkpoint; a fit killed with an
    older gaft could leave it behind (the final ``last.ckpt`` written, its adapter still of an earlier step,
    and the resumed fit, finding training finished, saving nothing). So a resumed fit compares every
    checkpoint of its folder with the ``training.global_step`` its adapter records when it starts, and
    rewrites a stale adapter from that checkpoint's own weights (docs/method.md §14 D8.8). Stage 2 never
    reads an adapter of another step than the checkpoint beside it.
    """

    def on_fit_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        super().on_fit_start(trainer, pl_module)
        if trainer.ckpt_path and trainer.is_global_zero and self.dirpath is not None:
            self.refresh(pl_module)  # the resumed checkpoint's weights are in the module by now

    def _save_checkpoint(self, trainer: pl.Trainer, filepath: str) -> None:
        module = trainer.lightning_module
        if trainer.is_global_zero and hasattr(module, "export_adapter") and getattr(module, "geo_steps", 1) != 0:
            # geo_steps 0: no step of this run had a loss term to learn from, no adapter to hand to Stage 2
            facts = {"checkpoint": Path(filepath).name}
            if self.monitor and self.monitor in trainer.callback_metrics:
                facts[self.monitor] = float(trainer.callback_metrics[self.monitor])
            module.export_adapter(adapter_path(filepath), **facts)
        super()._save_checkpoint(trainer, filepath)

    def _remove_checkpoint(self, trainer: pl.Trainer, filepath: str) -> None:
        super()._remove_checkpoint(trainer, filepath)
        if trainer.is_global_zero:
            adapter = adapter_path(filepath)
            adapter.unlink(missing_ok=True)
            adapter.with_suffix(".json").unlink(missing_ok=True)

    def refresh(self, pl_module: pl.LightningModule) -> list[Path]:
        """Rewrite every adapter of this folder whose record names another step than its checkpoint, from the
        checkpoint's weights; returns the adapter files rewritten. A checkpoint without adapter files keeps
        none (its fit had nothing to learn)."""
        import torch

        rewritten = []
        for checkpoint in sorted(Path(self.dirpath).glob("*.ckpt")):
            adapter = adapter_path(checkpoint)
            if not adapter.is_file() or not hasattr(pl_module, "export_adapter"):
                continue
            state = torch.load(checkpoint, map_location="cpu", weights_only=True)
            step = state.get("global_step")
            if _recorded_step(adapter) == step:
                continue
            facts: dict = {"checkpoint": checkpoint.name, "global_step": step, "epoch": state.get("epoch")}
            score = ((state.get("callbacks") or {}).get(self.state_key) or {}).get("current_score")
            if self.monitor and score is not None:
                facts[self.monitor] = float(score)
            with _weights_of(pl_module, state.get("state_dict") or {}):
                pl_module.export_adapter(adapter, **facts)
            rewritten.append(adapter)
        return rewritten


def _recorded_step(adapter: Path) -> int | None:
    """``training.global_step`` of an adapter's JSON record; None without a readable record beside it."""
    from gaft.adapters.io import json_path

    try:
        record = json.loads(json_path(adapter).read_text(encoding="utf-8"))
        return record["training"]["global_step"]
    except (OSError, ValueError, KeyError, TypeError):
        return None


@contextmanager
def _weights_of(module: pl.LightningModule, state_dict: dict):
    """The module holding ``state_dict``'s tensors (an adapter-only checkpoint) inside the block, its own after."""
    import torch

    own = module.state_dict()
    saved = {key: own[key].detach().clone() for key in state_dict if key in own}
    try:
        with torch.no_grad():
            module.load_state_dict(state_dict, strict=False)
        yield module
    finally:
        with torch.no_grad():
            module.load_state_dict(saved, strict=False)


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
