"""The adapter files beside a Stage 1 fit's checkpoints (the evidence callback: :mod:`gaft.modules.evidence`)."""

from __future__ import annotations

import json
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
    rewrites a stale adapter from that checkpoint's own weights (docs/method.md §14 D8.11). Stage 2 never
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
