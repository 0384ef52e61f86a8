"""DINOv2 backbone: ViT module, weight formats, attention rollout (docs/method.md §5-§6).

``BackboneConfig`` is the config-facing description (``backbone: {name: tiny}``,
``--model.backbone.weights FILE``); ``build_backbone`` turns a preset name, an optional weights file
and size overrides into a :class:`VisionTransformer`. Presets are dicts of constructor arguments
handed to the one builder.

The position grid of a weights file (37×37 in the release, trained at 518 px) is resized once at load,
by the rule the file's own code uses unless the config names one: the release's offset rule for Meta's
plain checkpoints, interpolation by size for its register checkpoints, Hugging Face and timm (see
:func:`pos_embed_rule`). A random backbone resizes by size, without antialias.
"""

from __future__ import annotations

import hashlib
import json
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import torch

from gaft.backbone.rollout import attention_rollout
from gaft.backbone.vit import POS_EMBED_INTERPOLATIONS, BackboneOutput, VisionTransformer, resize_pos_embed
from gaft.backbone.weights import (
    WeightsFormatError,
    convert_state_dict,
    count_register_tokens,
    detect_format,
    load_weights,
    pos_embed_rule,
    read_weights,
    resolve_weights_path,
)
from gaft.io import file_sha256

__all__ = [
    "POS_EMBED_INTERPOLATIONS",
    "PRESETS",
    "BackboneConfig",
    "BackboneOutput",
    "RandomInitWarning",
    "VisionTransformer",
    "WeightsFormatError",
    "attention_rollout",
    "build_backbone",
    "convert_state_dict",
    "count_register_tokens",
    "detect_format",
    "pos_embed_rule",
    "resize_pos_embed",
    "weights_sha256",
]

_VITS14 = {"patch_size": 14, "embed_dim": 384, "depth": 12, "num_heads": 6}
_VITB14 = {"patch_size": 14, "embed_dim": 768, "depth": 12, "num_heads": 12}
_VITL14 = {"patch_size": 14, "embed_dim": 1024, "depth": 24, "num_heads": 16}
_TINY = {"patch_size": 14, "embed_dim": 32, "depth": 2, "num_heads": 2, "layerscale_init": 1.0}
# the release's sizes (LayerScale in every block; weights carry a 37×37 position grid, 518 px); the
# ``_reg`` models add 4 register tokens after CLS
PRESETS: dict[str, dict[str, Any]] = {
    "dinov2_vits14": _VITS14,
    "dinov2_vitb14": _VITB14,
    "dinov2_vitl14": _VITL14,
    "dinov2_vits14_reg": {**_VITS14, "num_register_tokens": 4},
    "dinov2_vitb14_reg": {**_VITB14, "num_register_tokens": 4},
    "dinov2_vitl14_reg": {**_VITL14, "num_register_tokens": 4},
    # CPU-test size; LayerScale starts at 1 so that random blocks are far from the identity
    "tiny": _TINY,
    "tiny_reg": {**_TINY, "num_register_tokens": 4},
}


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
    **overrides: Any,
) -> VisionTransformer:
    """Build a preset backbone, optionally loading a weights file.

    Args:
        name: preset (``dinov2_vit{s,b,l}14``, the same with ``_reg``, ``tiny``, ``tiny_reg``).
        weights: weights file or Hugging Face directory (see :mod:`gaft.backbone.weights`); ``None``
            gives a random initialisation from ``seed`` and a :class:`RandomInitWarning`.
        img_size: working input size; the position embedding is resized to its grid at load time.
        device: where to build; ``"meta"`` builds shapes only (for counting parameters).
        pos_embed_interpolation: ``release`` or ``size`` (see :func:`resize_pos_embed`); ``None`` takes
            the weights file's own rule (:func:`pos_embed_rule`), ``size`` without weights.
        pos_embed_antialias: antialias of that resize; ``None`` likewise takes the file's own.
        overrides: further :class:`VisionTransformer` arguments (``depth``, ``embed_dim``, ...).
    """
    if name not in PRESETS:
        raise ValueError(f"unknown backbone {name!r}; known backbones: {', '.join(sorted(PRESETS))}")
    kwargs = {**PRESETS[name], **{k: v for k, v in overrides.items() if v is not None}, "img_size": img_size}
    meta = device is not None and torch.device(device).type == "meta"
    if meta and weights is not None:
        raise ValueError("a meta-device backbone holds no values; build it without weights")
    loaded = read_weights(weights) if weights is not None else None
    if loaded is not None and loaded.eps is not None and "eps" not in overrides:
        kwargs["eps"] = loaded.eps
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
            "DINOv2's. Pass a weights file to use DINOv2.",
            RandomInitWarning,
            stacklevel=2,
        )
    else:
        load_weights(model, loaded)
    return model.to(device) if device is not None else model


# BackboneConfig fields added after records were first written: hashed only when set
_LATER_FIELDS = ("pos_embed_interpolation", "pos_embed_antialias")


@dataclass
class BackboneConfig:
    """Backbone as a config value: preset name, weights file and optional size overrides.

    Args:
        name: preset name (see ``PRESETS``).
        weights: path of a weights file or Hugging Face directory; ``None`` = random init.
        img_size: working input size.
        depth, embed_dim, num_heads: override the preset's size (``None`` keeps it).
        seed: seed of the random initialisation (unused with weights).
        pos_embed_interpolation: ``release`` (the DINOv2 release's ``interpolate_offset=0.1`` rule) or
            ``size``; ``None`` = the weights format's own (``release`` for Meta's plain checkpoints).
        pos_embed_antialias: antialias of the position-grid resize; ``None`` = the format's own.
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
        )

    def weights_hash(self) -> str:
        """Identity of the backbone's values: sha256 of the weights file, or of this config when random.

        Settings added after the first records enter the hash only when set, so the hash of a config
        that leaves them at ``None`` is the one recorded before they existed.
        """
        if self.weights is None:
            fields = {k: v for k, v in asdict(self).items() if not (k in _LATER_FIELDS and v is None)}
            return hashlib.sha256(json.dumps({"random_init": fields}, sort_keys=True).encode()).hexdigest()
        return weights_sha256(self.weights)



def weights_sha256(path: str | Path) -> str:
    """sha256 of a weights file (of the tensor file inside a Hugging Face directory)."""
    return file_sha256(resolve_weights_path(path))
