"""Pretrain a compact backbone without hazard labels: geometry from RGB-D, or distillation from DINOv2.

    gaft synth --out synth/pretrain --preset pretrain --seed 1 --workers 2
    gaft pretrain --config configs/pretrain/demo.yaml                          # geometry, the demo's stand-in
    gaft pretrain --config configs/pretrain/distill.yaml --teacher dinov2_vits14_pretrain.pth \\
                  --data.root DIR --out runs/pretrain/distill                  # a small backbone from DINOv2

Writes OUT/backbone.safetensors (the DINOv2 release layout: ``--model.backbone.name PRESET
--model.backbone.weights OUT/backbone.safetensors`` anywhere), OUT/backbone.card.json (objective, corpus
fingerprint, steps, final losses, gaft version), OUT/checkpoints/last.ckpt and TensorBoard logs in
OUT/tensorboard. Resumable: a rerun continues from last.ckpt, and returns at once when the weights of
these settings and steps are written. The model's options are the top-level keys (``--backbone.name``,
``--objective``, ``--teacher``, ``--lr``); the corpus's are ``--data.*``.
"""

from __future__ import annotations

import sys

HELP = "pretrain a compact ViT (DINOv2 layout) on depth-derived geometry or by distillation from a teacher"


def add_arguments(parser) -> None:
    from gaft.data.pretrain_datamodule import PretrainDataModule
    from gaft.modules.pretrain import BackbonePretraining

    parser.add_argument("--out", required=True, help="output folder (weights, card, checkpoints, TensorBoard)")
    parser.add_argument("--max_steps", type=int, default=600, help="optimiser steps")
    parser.add_argument("--seed", type=int, default=0, help="seed of the student's init, augmentation and order")
    parser.add_argument("--val_every_n_steps", type=int, default=100, help="validation and last.ckpt every N steps")
    parser.add_argument("--accelerator", default="cpu", help="cpu, cuda, auto")
    parser.add_argument("--progress", type=bool, default=True, nargs="?", const=True, help="show a progress bar")
    parser.add_class_arguments(BackbonePretraining, nested_key=None, instantiate=False)
    parser.add_class_arguments(PretrainDataModule, "data")


def run(cfg) -> int:
    import inspect

    from gaft.errors import UserError
    from gaft.modules.pretrain import BackbonePretraining
    from gaft.pipelines.pretrain import pretrain

    names = [p for p in inspect.signature(BackbonePretraining).parameters if p != "self"]
    try:
        if cfg.data.size != cfg.backbone.img_size:
            raise UserError(f"--data.size {cfg.data.size} differs from --backbone.img_size {cfg.backbone.img_size}; "
                            "set them equal")
        model = BackbonePretraining(**{n: cfg[n] for n in names})
        card = pretrain(model, cfg.data, cfg.out, cfg.max_steps, seed=cfg.seed, val_every_n_steps=cfg.val_every_n_steps,
                        accelerator=cfg.accelerator, progress=cfg.progress)
    except UserError as err:
        print(f"gaft pretrain: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"gaft pretrain: interrupted; run it again to continue from {cfg.out}/checkpoints/last.ckpt",
              file=sys.stderr)
        return 130
    losses = card["final_losses"]
    shown = ", ".join(f"{k} {v:.4f}" for k, v in sorted(losses.items()) if k.startswith("val/"))
    state = "already pretrained" if card.get("cached") else f"pretrained in {card['seconds']:.0f} s"
    print(f"{card['backbone']['name']} ({card['objective']}, {card['steps']} steps): {state}; {shown or 'no val'}")
    print(f"weights: {cfg.out}/backbone.safetensors ({card['use']})")
    return 0
