"""DINOv2 backbone: ViT module, weight formats and names, position grids, identity, rollout (docs/method.md §5-§6).

``BackboneConfig`` is the config-facing description (``backbone: {name: tiny}``,
``--model.backbone.weights dinov2_vits14``); ``build_backbone`` turns a preset name, optional weights
(a path, a release name or a Hugging Face id: :mod:`gaft.backbone.resolve`) and size overrides into a
:class:`VisionTransformer`. Presets are factories of constructor arguments in the ``BACKBONES``
registry (:mod:`gaft.backbone.presets`).

A backbone keeps the position grid its weights store (37×37 in the release, trained at 518 px) and
resamples it for each input size from that grid, by the rule the file's own code uses unless the config
names one: the release's offset rule for Meta's plain checkpoints, interpolation by size for its
register checkpoints, Hugging Face and timm (:func:`pos_embed_rule`, :mod:`gaft.backbone.pos_embed`).
A random backbone stores its working grid and resizes by size, without antialias. What identifies a
backbone in records is :class:`BackboneIdentity` (:mod:`gaft.backbone.identity`).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch

from gaft.backbone.identity import BackboneIdentity, backbone_sha256, config_fields
from gaft.backbone.pos_embed import POS_EMBED_INTERPOLATIONS, resize_pos_embed
from gaft.backbone.presets import BACKBONES, PRESETS
from gaft.backbone.resolve import WeightsNotFoundError, resolve_weights
from gaft.backbone.rollout import attention_rollout
from gaft.backbone.vit import BackboneOutput, VisionTransformer
from gaft.backbone.weights import (
    WeightsFormatError,
    convert_state_dict,
    count_register_tokens,
    detect_format,
    load_weights,
    pos_embed_rule,
    read_weights,
    stored_pos_grid,
)

__all__ = [
    "BACKBONES",
    "POS_EMBED_INTERPOLATIONS",
    "PRESETS",
    "BackboneConfig",
    "BackboneIdentity",
    "BackboneOutput",
    "RandomInitWarning",
    "VisionTransformer",
    "WeightsFormatError",
    "WeightsNotFoundError",
    "attention_rollout",
    "backbone_sha256",
    "build_backbone",
    "convert_state_dict",
    "count_register_tokens",
    "detect_format",
    "pos_embed_rule",
    "resize_pos_embed",
    "resolve_weights",
]


class RandomInitWarning(UserWarning):
    """The backbone was built without weights."""


def build_backbone(
    name: str = "dinov2_vits14",
    weights: str | Path | None = None,
    *,
    img_size: int = 224,
    seed: int = 0,
    device: str | torch.device | None = None,
    pos_embed_interpolation: str | None = None,
    pos_embed_antialias: bool | None = None,
    offline: bool = False,
    **overrides: Any,
) -> VisionTransformer:
    """Build a preset backbone, optionally loading a weights file.

    Args:
        name: preset (``dinov2_vit{s,b,l}14``, the same with ``_reg``, ``tiny``, ``tiny_reg``).
        weights: weights file, Hugging Face directory, release name (``dinov2_vits14``) or hub id
            (:mod:`gaft.backbone.resolve`); ``None`` gives a random initialisation from ``seed`` and a
            :class:`RandomInitWarning`.
        img_size: working input size (the stored position grid is resampled for it, and for any other).
        device: where to build; ``"meta"`` builds shapes only (for counting parameters).
        pos_embed_interpolation: ``release`` or ``size`` (see :func:`resize_pos_embed`); ``None`` takes
            the weights file's own rule (:func:`pos_embed_rule`), ``size`` without weights.
        pos_embed_antialias: antialias of that resize; ``None`` likewise takes the file's own.
        offline: resolve a weights name without the network (also ``GAFT_OFFLINE=1``, ``HF_HUB_OFFLINE=1``).
        overrides: further :class:`VisionTransformer` arguments (``depth``, ``embed_dim``, ...).
    """
    if name not in PRESETS:
        raise ValueError(f"unknown backbone {name!r}; known backbones: {', '.join(sorted(PRESETS))}")
    kwargs = {**PRESETS[name], **{k: v for k, v in overrides.items() if v is not None}, "img_size": img_size}
    meta = device is not None and torch.device(device).type == "meta"
    if meta and weights is not None:
        raise ValueError("a meta-device backbone holds no values; build it without weights")
    loaded = read_weights(resolve_weights(weights, offline=offline).path) if weights is not None else None
    if loaded is not None and loaded.eps is not None and "eps" not in overrides:
        kwargs["eps"] = loaded.eps
    if loaded is not None and stored_pos_grid(loaded.state_dict) is not None:
        kwargs["pos_embed_grid"] = stored_pos_grid(loaded.state_dict)  # kept, resampled per input size
    rule = pos_embed_rule(loaded.state_dict) if loaded is not None else ("size", False)
    kwargs["pos_embed_interpolation"] = rule[0] if pos_embed_interpolation is None else pos_embed_interpolation
    kwargs["pos_embed_antialias"] = rule[1] if pos_embed_antialias is None else bool(pos_embed_antialias)
    if meta:
        with torch.device("meta"):
            return VisionTransformer(**kwargs)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)  # a random backbone is a fixed function of the seed, so its hash names it
        model = VisionTransformer(**kwargs)
    if loaded is None:
        warnings.warn(
            f"backbone {name!r} built without weights: random initialisation (seed {seed}); results are not "
            "DINOv2's. Pass weights (a file or a name such as dinov2_vits14) to use DINOv2.",
            RandomInitWarning,
            stacklevel=2,
        )
    else:
        load_weights(model, loaded)
    return model.to(device) if device is not None else model


@dataclass
class BackboneConfig:
    """Backbone as a config value: preset name, weights file and optional size overrides.

    Args:
        name: preset name (see ``PRESETS``).
        weights: a weights file or Hugging Face directory, a release name (``dinov2_vits14``) or a hub id
            (``facebook/dinov2-small``), see :mod:`gaft.backbone.resolve`; ``None`` = random init.
        img_size: working input size.
        depth, embed_dim, num_heads: override the preset's size (``None`` keeps it).
        seed: seed of the random initialisation (unused with weights).
        pos_embed_interpolation: ``release`` (the DINOv2 release's ``interpolate_offset=0.1`` rule) or
            ``size``; ``None`` = the weights format's own (``release`` for Meta's plain checkpoints).
        pos_embed_antialias: antialias of the position-grid resize; ``None`` = the format's own.
        offline: never touch the network when resolving a weights name (``GAFT_OFFLINE=1`` and
            ``HF_HUB_OFFLINE=1`` do the same); how weights are found, so no part of the identity.
    """

    name: str = "dinov2_vits14"
    weights: str | None = None
    img_size: int = 224
    depth: int | None = None
    embed_dim: int | None = None
    num_heads: int | None = None
    seed: int = 0
    pos_embed_interpolation: Literal["release", "size"] | None = None
    pos_embed_antialias: bool | None = None
    offline: bool = False

    def build(self, device: str | torch.device | None = None) -> VisionTransformer:
        """The backbone this config describes (see :func:`build_backbone`)."""
        return build_backbone(
            self.name,
            self.weights,
            img_size=self.img_size,
            seed=self.seed,
            device=device,
            depth=self.depth,
            embed_dim=self.embed_dim,
            num_heads=self.num_heads,
            pos_embed_interpolation=self.pos_embed_interpolation,
            pos_embed_antialias=self.pos_embed_antialias,
            offline=self.offline,
        )

    def weights_hash(self) -> str:
        """Identity of the backbone's values (:func:`gaft.backbone.identity.backbone_sha256`)."""
        return backbone_sha256(self)

    def identity(self, weights_sha256: str | None = None, backbone: VisionTransformer | None = None
                 ) -> BackboneIdentity:
        """This backbone's :class:`BackboneIdentity` (the record adapters, caches and bundles hold)."""
        return BackboneIdentity.of(self, weights_sha256, backbone)

    def fields(self) -> dict[str, Any]:
        """The fields that describe the backbone (``offline`` left out): a run's settings record these."""
        return config_fields(self)
