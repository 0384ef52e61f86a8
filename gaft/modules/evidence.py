"""Stage 1 evidence (docs/method.md §8): did the rollout R move onto M*? Frozen vs adapted, frame by frame.

Each frame of the held-out traversal sequences goes through the backbone twice, with its adapters off
(frozen) and on (adapted), both with attention. On the same frame the two passes give R_frozen and
R_adapted; with M* and W_valid, each gives L_geo (Eq. 4) and the Pearson correlation of R and M* over the
valid pixels (:func:`gaft.modules.losses.rollout_correlation`), and the two CLS tokens give L_KL (Eq. 5).
Means run over frames with a usable prior (L_geo, r) and over readable frames (L_KL), as in training
(docs/method.md §14 D8.1, D8.2). Computed in float32 whatever the training precision.

The figure shows the first frames of the split (the TensorBoard preview's): RGB | M* | R frozen | R adapted.
:class:`Stage1Evidence` (a callback of ``configs/gaft/*.yaml``) runs this at the end of a fit and hands the
numbers to :mod:`gaft.evaluation.stage1_evidence`, which owns the files: their record, figure, writing,
reading and finding (for the report, :mod:`gaft.evaluation.report.stage1`).
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import numpy as np
import torch
from torch import Tensor

from gaft.data.preprocess import IMAGENET_MEAN, IMAGENET_STD
from gaft.evaluation.stage1_evidence import EVIDENCE_FIGURE, evidence_figure, evidence_record, write_evidence
from gaft.modules.callbacks import adapter_path
from gaft.modules.losses import geo_error, kl_divergence, rollout_correlation, stage1_loss

PER_FRAME = ("loss_geo_frozen", "loss_geo_adapted", "corr_frozen", "corr_adapted", "loss_kl")


@torch.no_grad()
def evidence_of_batch(model, batch: dict[str, Any]) -> dict[str, Tensor]:
    """Per-frame evidence of one Stage 1 batch, frozen and adapted on the same frames.

    ``model`` provides ``rollout(images, out_size) -> (cls [B, D], R [B, H, W])`` and ``adapter.disabled()``
    (:class:`gaft.modules.stage1.GeoAnchoredAdaptation`). Returns ``[B]`` tensors named as
    :data:`PER_FRAME` (NaN where a value is undefined), ``geo`` and ``readable`` ``[B]`` bool, and the maps
    ``R_frozen``, ``R_adapted`` ``[B, H, W]``.
    """
    device = next(iter(model.adapter.parameters())).device
    images = batch["image"].to(device)  # [B, 3, S, S]
    prior = batch["prior"].to(device).float()  # [B, S, S]
    ok = batch["ok"].to(device, torch.bool)
    valid = batch["valid"].to(device).float() * ok[:, None, None]
    readable = batch["has_image"].to(device, torch.bool)
    size = tuple(prior.shape[-2:])
    with model.adapter.disabled():
        z_frozen, r_frozen = model.rollout(images, size)
    z_adapt, r_adapt = model.rollout(images, size)
    nan = torch.tensor(math.nan, device=device)
    out: dict[str, Tensor] = {"R_frozen": r_frozen.float(), "R_adapted": r_adapt.float(), "readable": readable}
    for name, maps in (("frozen", r_frozen), ("adapted", r_adapt)):
        error, used = geo_error(maps, prior, valid)  # used: Σ W_valid > 0, the same frames for both passes
        out[f"loss_geo_{name}"] = torch.where(used, error, nan)
        out[f"corr_{name}"] = rollout_correlation(maps, prior, valid)[0]
    out["geo"] = used
    out["loss_kl"] = torch.where(readable, kl_divergence(z_frozen, z_adapt), nan)
    return out


@dataclass
class Evidence:
    """Per-frame evidence of a set of frames and the maps of the figure's frames."""

    frame_ids: list[str] = field(default_factory=list)
    values: dict[str, list[float]] = field(default_factory=lambda: {k: [] for k in PER_FRAME})
    figure: list[dict[str, np.ndarray | str | float]] = field(default_factory=list)

    def add(self, batch: dict[str, Any], result: dict[str, Tensor], figure_frames: int) -> None:
        ids = [str(f) for f in batch["frame_id"]]
        self.frame_ids += ids
        for key in PER_FRAME:
            self.values[key] += result[key].double().cpu().tolist()
        for i in range(min(len(ids), figure_frames - len(self.figure))):
            if not bool(result["readable"][i]):
                continue
            self.figure.append({
                "frame_id": ids[i],
                "rgb": _rgb(batch["image"][i]),
                "prior": batch["prior"][i].float().cpu().numpy(),
                "valid": (batch["valid"][i].float() * float(bool(batch["ok"][i]))).cpu().numpy(),
                "R_frozen": result["R_frozen"][i].cpu().numpy(),
                "R_adapted": result["R_adapted"][i].cpu().numpy(),
                **{key: float(result[key][i]) for key in PER_FRAME},
            })  # fmt: skip

    def summary(self, beta_kl: float) -> dict[str, Any]:
        """The means of the JSON file: ``frozen``/``adapted`` sections, frame counts, the adapted ``loss``."""
        v = {k: np.asarray(x, dtype=np.float64) for k, x in self.values.items()}

        def mean(key: str) -> float | None:
            known = v[key][np.isfinite(v[key])]
            return float(known.mean()) if known.size else None

        def count(key: str) -> int:
            return int(np.isfinite(v[key]).sum())

        adapted_geo, kl = mean("loss_geo_adapted"), mean("loss_kl")
        return {
            "frames": len(self.frame_ids),
            "frames_geo": count("loss_geo_adapted"),  # frames whose prior is usable
            "frames_kl": count("loss_kl"),  # readable frames
            "frozen": {"loss_geo": mean("loss_geo_frozen"), "corr": mean("corr_frozen"),
                       "corr_frames": count("corr_frozen")},
            "adapted": {"loss_geo": adapted_geo, "corr": mean("corr_adapted"), "corr_frames": count("corr_adapted"),
                        "loss_kl": kl},
            "beta_kl": float(beta_kl),
            "loss": None if adapted_geo is None or kl is None else stage1_loss(adapted_geo, kl, beta_kl),
        }  # fmt: skip

    def per_frame(self) -> dict[str, list]:
        """Per-frame values, JSON-ready (undefined values as null)."""
        return {"frame_id": list(self.frame_ids),
                **{k: [x if math.isfinite(x) else None for x in self.values[k]] for k in PER_FRAME}}


def collect_evidence(model, batches: Iterable[dict[str, Any]], figure_frames: int = 4,
                     max_frames: int | None = None) -> Evidence:
    """:func:`evidence_of_batch` over ``batches`` (at most ``max_frames`` frames), in eval mode, then restored."""
    evidence = Evidence()
    was_training = model.training
    model.eval()
    try:
        for batch in batches:
            if max_frames is not None and len(evidence.frame_ids) >= max_frames:
                break
            if max_frames is not None and len(evidence.frame_ids) + len(batch["frame_id"]) > max_frames:
                keep = max_frames - len(evidence.frame_ids)
                batch = {k: v[:keep] for k, v in batch.items()}
            evidence.add(batch, evidence_of_batch(model, batch), figure_frames)
    finally:
        model.train(was_training)
    return evidence


def _rgb(image: Tensor) -> np.ndarray:
    """Normalised ``[3, S, S]`` → ``[S, S, 3]`` float in [0, 1]."""
    x = image.float().cpu().numpy().transpose(1, 2, 0) * IMAGENET_STD + IMAGENET_MEAN
    return np.clip(x, 0.0, 1.0)


class Stage1Evidence(pl.Callback):
    """At the end of a fit, the Stage 1 evidence of the adapter Stage 2 will use, on the held-out sequences.

    Writes ``stage1_evidence.json`` (L_geo and corr(R, M*) with adapters off and on, L_KL; per frame and as
    means) and ``stage1_evidence.png`` (RGB | M* | R frozen | R adapted of the first ``frames`` validation
    frames) into the fit's log directory, beside ``checkpoints/`` (:func:`collect_evidence`,
    :func:`gaft.evaluation.stage1_evidence.write_evidence`). Rank 0 only; the module's weights are restored afterwards.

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
        record = evidence_record(evidence.summary(pl_module.beta_kl), evidence.per_frame(),
                                 [str(f["frame_id"]) for f in evidence.figure], **facts)
        weights = "random init" if config.weights is None else Path(config.weights).name
        png = evidence_figure(evidence.figure, title=f"{'/'.join(out.parts[-3:])}: {facts['adapter_weights']}, "
                                                     f"backbone {config.name} ({weights}); held-out frames")
        return write_evidence(out, record, png)
