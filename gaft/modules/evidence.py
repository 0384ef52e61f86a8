"""Stage 1 evidence (docs/method.md §8): did the rollout R move onto M*? Frozen vs adapted, frame by frame.

Each frame of the held-out traversal sequences goes through the backbone twice, with its adapters off
(frozen) and on (adapted), both with attention. On the same frame the two passes give R_frozen and
R_adapted; with M* and W_valid, each gives L_geo (Eq. 4) and the Pearson correlation of R and M* over the
valid pixels (:func:`gaft.modules.losses.rollout_correlation`), and the two CLS tokens give L_KL (Eq. 5).
Means run over frames with a usable prior (L_geo, r) and over readable frames (L_KL), as in training
(docs/method.md §14 D8.1, D8.2). Computed in float32 whatever the training precision.

The figure shows the first frames of the split (the TensorBoard preview's): RGB | M* | R frozen | R adapted.
:class:`gaft.modules.callbacks.Stage1Evidence` runs this at the end of a fit; where the files go and how
a report finds them: :mod:`gaft.evaluation.stage1_evidence`.
"""

from __future__ import annotations

import io
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from gaft.data.preprocess import IMAGENET_MEAN, IMAGENET_STD
from gaft.evaluation.stage1_evidence import FORMAT, VERSION
from gaft.modules.losses import geo_error, kl_divergence, rollout_correlation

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
            "loss": None if adapted_geo is None or kl is None else adapted_geo + beta_kl * kl,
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


def evidence_record(evidence: Evidence, beta_kl: float, **facts: Any) -> dict[str, Any]:
    """The whole ``stage1_evidence.json``: format, means, ``facts`` (adapter, backbone, split ...), per frame."""
    return {"format": FORMAT, "version": VERSION, **evidence.summary(beta_kl), **facts,
            "figure_frames": [str(f["frame_id"]) for f in evidence.figure], "per_frame": evidence.per_frame()}


def evidence_figure(evidence: Evidence, title: str = "") -> bytes | None:
    """PNG bytes: one row per figure frame, RGB | M* | R frozen | R adapted (viridis, 0 to 1); None without frames."""
    if not evidence.figure:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = len(evidence.figure)
    fig, axes = plt.subplots(rows, 4, figsize=(10.4, 2.75 * rows + 0.5), squeeze=False, constrained_layout=True)
    grey = plt.get_cmap("viridis").with_extremes(bad="0.55")
    for row, frame in zip(axes, evidence.figure):
        invalid = frame["valid"] <= 0
        row[0].imshow(frame["rgb"])
        row[0].set_title(f"RGB  {frame['frame_id']}", fontsize=8)
        row[1].imshow(np.ma.masked_where(invalid, frame["prior"]), cmap=grey, vmin=0, vmax=1)
        row[1].set_title("M* (grey: no valid depth)", fontsize=8)
        for ax, name in ((row[2], "frozen"), (row[3], "adapted")):
            ax.imshow(frame[f"R_{name}"], cmap="viridis", vmin=0, vmax=1)
            ax.set_title(f"R {name}: r = {_text(frame[f'corr_{name}'], 2)}, "
                         f"L_geo = {_text(frame[f'loss_geo_{name}'], 3)}", fontsize=8)
        for ax in row:
            ax.set_xticks([])
            ax.set_yticks([])
    if title:
        fig.suptitle(title, fontsize=9)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=90)
    plt.close(fig)
    return buffer.getvalue()


def _text(value: float, digits: int) -> str:
    return f"{value:.{digits}f}" if math.isfinite(value) else "—"


def _rgb(image: Tensor) -> np.ndarray:
    """Normalised ``[3, S, S]`` → ``[S, S, 3]`` float in [0, 1]."""
    x = image.float().cpu().numpy().transpose(1, 2, 0) * IMAGENET_STD + IMAGENET_MEAN
    return np.clip(x, 0.0, 1.0)
