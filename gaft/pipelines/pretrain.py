"""``gaft pretrain``: train a compact backbone, resumably, and write it as a release-format weights file + card.

The output folder ``OUT`` holds::

    OUT/pretrain.json              the settings (a rerun with other settings is refused, naming the keys)
    OUT/checkpoints/last.ckpt      resumable state (student, heads, optimiser, loop, data order)
    OUT/tensorboard/               scalars (train/*, val/*) and the prediction grid
    OUT/backbone.safetensors       the student alone, in the DINOv2 release layout (``--model.backbone.weights``)
    OUT/backbone.card.json         objective, corpus fingerprint, steps, final losses, gaft version, hashes

A rerun with the same settings and the same ``max_steps`` finds the weights written and returns at once
(the demo's cache); a larger ``max_steps`` continues from ``last.ckpt``. Settings that change what is
computed are compared; ``num_workers``, progress and preview settings may change freely.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from gaft.errors import UserError
from gaft.io import atomic_write, file_sha256, write_json
from gaft.records import differences

WEIGHTS_FILE = "backbone.safetensors"
CARD_FILE = "backbone.card.json"
SETTINGS_FILE = "pretrain.json"
CARD_FORMAT, CARD_VERSION = "gaft-pretrained-backbone", 1
FREE = {"num_workers", "preview_every_n_steps", "preview_frames", "progress", "max_steps", "val_every_n_steps"}


class PretrainFolderError(UserError, ValueError):
    """The output folder holds a pretraining with other settings."""


def settings_record(model, data, seed: int) -> dict[str, Any]:
    """What makes one pretraining: the student, objective and optimiser, the corpus and its preprocessing, the seed."""
    m = model
    return {"backbone": asdict(m.backbone_config), "objective": m.objective, "teacher": m.teacher_record(),
            "distill_weight": m.distill_weight, "lr": m.lr, "weight_decay": m.weight_decay, "betas": list(m.betas),
            "warmup_frac": m.warmup_frac, "min_lr_frac": m.min_lr_frac, "flip": m.flip, "jitter": m.jitter,
            "data": data.record(), "seed": int(seed),
            **({"tint": m.tint} if m.tint else {})}  # recorded when set, so records made before it still match


def _check_folder(out: Path, record: dict[str, Any], max_steps: int) -> str:
    """``fresh``, ``resume`` or ``done`` for this folder; refuses one made with other settings."""
    path = out / SETTINGS_FILE
    if not path.is_file():
        return "fresh"
    try:
        saved = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise PretrainFolderError(f"{path}: not valid JSON ({exc}); remove the folder or use another --out") from exc
    changed = differences(saved.get("settings", {}), record)
    if changed:
        raise PretrainFolderError(f"{out} holds a pretraining with other settings ({'; '.join(changed)}); use "
                                  "another --out, or remove the folder to start again")
    card = out / CARD_FILE
    if card.is_file() and (out / WEIGHTS_FILE).is_file():
        if json.loads(card.read_text()).get("steps") == max_steps:
            return "done"
    return "resume" if (out / "checkpoints" / "last.ckpt").is_file() else "fresh"


def _trainer(out: Path, max_steps: int, val_every: int, accelerator: str, progress: bool):
    import lightning.pytorch as pl
    from lightning.pytorch.callbacks import ModelCheckpoint, RichProgressBar
    from lightning.pytorch.loggers import TensorBoardLogger

    from gaft.modules.pretrain import PredictionGrid

    callbacks = [ModelCheckpoint(dirpath=out / "checkpoints", save_last=True, save_top_k=0,
                                 every_n_train_steps=val_every), PredictionGrid()]
    if progress:
        callbacks.append(RichProgressBar())
    return pl.Trainer(max_steps=max_steps, accelerator=accelerator, devices=1, precision="32-true",
                      logger=TensorBoardLogger(save_dir=str(out), name="tensorboard", version="",
                                               default_hp_metric=False),
                      callbacks=callbacks, check_val_every_n_epoch=None, val_check_interval=val_every,
                      log_every_n_steps=min(10, val_every), enable_progress_bar=progress,
                      enable_model_summary=False, num_sanity_val_steps=0)


def pretrain(model, data, out: str | Path, max_steps: int, seed: int = 0, val_every_n_steps: int = 50,
             accelerator: str = "cpu", progress: bool = True) -> dict[str, Any]:
    """Run (or resume, or find done) one pretraining into ``out``; returns the card."""
    import lightning.pytorch as pl

    if max_steps < 1 or val_every_n_steps < 1:
        raise PretrainFolderError(f"max_steps and val_every_n_steps must be >= 1, got {max_steps} and "
                                  f"{val_every_n_steps}")
    out = Path(out)
    record = settings_record(model, data, seed)
    state = _check_folder(out, record, max_steps)
    if state == "done":
        return {**json.loads((out / CARD_FILE).read_text()), "cached": True}
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / SETTINGS_FILE, {"settings": record})
    pl.seed_everything(seed, workers=True, verbose=False)
    trainer = _trainer(out, max_steps, min(val_every_n_steps, max_steps), accelerator, progress)
    start = time.perf_counter()
    ckpt = out / "checkpoints" / "last.ckpt" if state == "resume" else None
    trainer.fit(model, datamodule=data, ckpt_path=ckpt)
    seconds = time.perf_counter() - start
    if trainer.global_step < max_steps:  # interrupted (Ctrl-C): last.ckpt resumes it
        raise KeyboardInterrupt
    losses = {k: round(float(v), 6) for k, v in trainer.callback_metrics.items() if k.startswith("train/")}
    trainer.validate(model, datamodule=data, verbose=False)  # the final weights' held-out losses
    losses.update({k: round(float(v), 6) for k, v in trainer.callback_metrics.items() if k.startswith("val/")})
    return write_outputs(out, model, data, record, max_steps, losses, seconds)


def write_outputs(out: Path, model, data, record: dict, steps: int, losses: dict, seconds: float) -> dict[str, Any]:
    """The weights file (release layout, via a temporary name) and its card, the card last."""
    from safetensors.torch import save

    from gaft.version import __version__

    weights = atomic_write(out / WEIGHTS_FILE, save(model.backbone_state(), metadata={"format": "pt"}))
    vit = model.backbone
    card = {
        "format": CARD_FORMAT, "version": CARD_VERSION, "gaft_version": __version__,
        "what": "compact ViT pretrained by gaft (a stand-in for DINOv2 where its weights cannot be had)",
        "backbone": {"name": model.backbone_config.name, "img_size": vit.img_size, "patch_size": vit.patch_size,
                     "embed_dim": vit.embed_dim, "depth": vit.depth, "num_heads": vit.num_heads,
                     "parameters": sum(p.numel() for p in vit.parameters())},
        "objective": model.objective, "teacher": record["teacher"], "steps": int(steps),
        "corpus": {**record["data"], "frames": {"train": len(data.train_set), "val": len(data.val_set)},
                   "skipped": data.skipped, "without_ground_plane": data.no_plane},
        "final_losses": losses, "seconds": round(seconds, 1), "weights": WEIGHTS_FILE,
        "weights_sha256": file_sha256(weights), "settings": record,
        "use": f"--model.backbone.name {model.backbone_config.name} --model.backbone.weights {weights}",
    }
    write_json(out / CARD_FILE, card)
    return card


__all__ = ["CARD_FILE", "WEIGHTS_FILE", "PretrainFolderError", "pretrain", "settings_record"]
