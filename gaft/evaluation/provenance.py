"""What an evaluation was made from: its backbone, its adapter and the Stage 1 run behind it (docs/method.md §11).

A report names the backbone honestly (a frozen *tiny random* ViT is not "Frozen DINOv2") and shows the
scale of a LoRA update (α or α/r, docs/method.md §14 D7.1), so it reads the records that the evaluations
point to: ``summary.json``'s ``backbone`` (name and sha256 of the values), the adapter file's JSON record
(``adapter_file``: backbone weights or ``null`` for a random init, the adapter's ``r``, ``alpha`` and
``alpha_mode``) and the Stage 1 evidence file (:mod:`gaft.evaluation.stage1_evidence`). A random
initialisation is known from an adapter or evidence record of the same backbone values (sha256), so a
frozen evaluation of the same random ViT is recognised too.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gaft.backbone.identity import BackboneIdentity
from gaft.evaluation.evaluations import RunInfo
from gaft.evaluation.paper import DINOV2


@dataclass(frozen=True)
class Backbone:
    """The backbone of an evaluation as a report names it."""

    name: str | None  # preset (``dinov2_vits14``, ``tiny``), None where the summary does not say
    random_init: bool | None  # None: not known
    pretrained_by_gaft: str | None = None  # what ``gaft pretrain`` trained it on (its card), e.g. "synthetic depth"

    @property
    def is_dinov2(self) -> bool:
        """DINOv2 with its weights: what the paper's columns were measured on (an unknown name counts as DINOv2)."""
        return (self.name is None or self.name.startswith("dinov2")) and not self.random_init

    @property
    def text(self) -> str:
        """``DINOv2``, or what it is instead: ``tiny ViT, random init``, ``dinov2_vits14 ViT, random init``."""
        if self.is_dinov2:
            return DINOV2
        if self.pretrained_by_gaft and not self.random_init:
            return f"{self.name} ViT pretrained by gaft on {self.pretrained_by_gaft}, a stand-in for DINOv2"
        return f"{self.name} ViT" + (", random init" if self.random_init else "")


def pretrained_by_gaft(weights: str | None) -> str | None:
    """What ``gaft pretrain`` trained a weights file on, from the card beside it (``backbone.card.json``):
    "synthetic depth" for the geometry objective on a ``gaft synth`` corpus, "depth" on another corpus,
    "a DINOv2 teacher" for distillation; None when the file has no card (not made by gaft pretrain)."""
    if not weights:
        return None
    path = Path(weights)
    card_file = path.with_name(path.name.split(".")[0] + ".card.json")
    try:
        card = json.loads(card_file.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(card, Mapping) or card.get("format") != "gaft-pretrained-backbone":
        return None
    objective = str(card.get("objective") or "")
    root = (card.get("corpus") or {}).get("root") if isinstance(card.get("corpus"), Mapping) else None
    synthetic = bool(root) and any((p / "synth.json").is_file() for p in (Path(root), Path(root).parent))
    parts = []
    if "geometry" in objective:
        parts.append("synthetic depth" if synthetic else "depth")
    if "distill" in objective:
        parts.append("a DINOv2 teacher")
    return " and ".join(parts) or objective or None


def adapter_record(info: RunInfo) -> dict[str, Any] | None:
    """The JSON record of the adapter file an evaluation read (``summary.json`` ``adapter_file``), or None."""
    from gaft.adapters.io import read_adapter_record

    file = info.summary.get("adapter_file")
    if not file:
        return None
    path = Path(file)
    try:
        return read_adapter_record(path) if path.is_file() else None
    except (OSError, ValueError):
        return None


def _stage1_weights_path(info: RunInfo) -> str | None:
    """The weights path the Stage 1 fit of an evaluation's adapter was given (its run's ``config.yaml``; a
    record keeps only the file name), or None."""
    file = info.summary.get("adapter_file")
    if not file:
        return None
    config = Path(file).parent.parent / "config.yaml"
    try:
        import yaml

        backbone = yaml.safe_load(config.read_text())["model"]["init_args"]["backbone"]
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None
    weights = backbone.get("weights") if isinstance(backbone, Mapping) else None
    return weights if isinstance(weights, str) else None


def lora_scale(record: Mapping[str, Any] | None) -> float | None:
    """The factor in front of B A of a LoRA adapter record (α, or α / r under ``alpha_mode: ratio``), else None."""
    adapter = (record or {}).get("adapter") or {}
    args = adapter.get("init_args") or {}
    if "alpha" not in args or "r" not in args:
        return None
    alpha, r = float(args["alpha"]), int(args["r"])
    return alpha / r if args.get("alpha_mode", "absolute") == "ratio" else alpha


def _summary_backbone(info: RunInfo) -> tuple[str | None, str | None]:
    backbone = info.summary.get("backbone")
    if isinstance(backbone, Mapping):
        identity = BackboneIdentity.from_record(backbone)
        return identity.name, identity.weights_sha256
    return (backbone if isinstance(backbone, str) else None), None


def backbones(infos: Iterable[RunInfo], records: Iterable[Mapping[str, Any]] = ()) -> dict[str, Backbone]:
    """The backbone of every entry (label → :class:`Backbone`), from summaries, adapter and evidence records.

    ``records`` are further records with a ``backbone`` ({name, weights, weights_sha256}), e.g. Stage 1
    evidence. Where an entry's run directories disagree, the first one's backbone is shown.
    """
    infos = list(infos)
    weights: dict[str, bool] = {}  # sha256 of the values → random init
    cards: dict[str, str] = {}  # sha256 of the values → what gaft pretrain trained them on
    paths = [(adapter_record(i), _stage1_weights_path(i)) for i in infos]
    for record, path in [*((r, p) for r, p in paths if r), *((r, None) for r in records)]:
        identity = BackboneIdentity.from_record(record.get("backbone"))
        if identity.weights_sha256:
            weights[identity.weights_sha256] = identity.random_init
            trained_on = pretrained_by_gaft(path) or pretrained_by_gaft(identity.weights)
            if trained_on:
                cards[identity.weights_sha256] = trained_on
    out: dict[str, Backbone] = {}
    for info in infos:
        if info.label in out:
            continue
        name, sha = _summary_backbone(info)
        out[info.label] = Backbone(name, weights.get(sha) if sha else None, cards.get(sha) if sha else None)
    return out
