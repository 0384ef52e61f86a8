"""A backbone's identity: the one record type and the one hash every file that names a backbone uses.

What identifies a backbone is its preset, its architecture and the SHA-256 of its values: of the
weights file (of the tensor file inside a Hugging Face directory), or of its config when it is a
seeded random initialisation. :class:`BackboneIdentity` holds that and writes it in each on-disk shape
gaft has used, unchanged, so that files written before still load:

- :meth:`BackboneIdentity.record` (adapter files, Stage 1 evidence, probe files, bundles' provenance)::

      {"name": "dinov2_vits14", "weights": "dinov2_vits14_pretrain.pth", "weights_sha256": "...",
       "architecture": {"patch_size": 14, "embed_dim": 384, "depth": 12, "num_heads": 6, "img_size": 224}}

- :meth:`BackboneIdentity.cache_key` (the feature cache): name, hash, ``img_size``, ``depth``,
  ``embed_dim``, ``num_heads`` and, with weights, the position-grid resize rule;
- :meth:`BackboneIdentity.summary` (``summary.json``): name and hash.

:meth:`BackboneIdentity.from_record` reads any of them back (a report tells a random initialisation
from the weights by it).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any

from gaft.backbone.presets import PRESETS
from gaft.backbone.resolve import resolve_weights, weights_label
from gaft.backbone.weights import resolve_weights_path
from gaft.io import file_sha256

if TYPE_CHECKING:
    from gaft.backbone import BackboneConfig
    from gaft.backbone.vit import VisionTransformer

ARCHITECTURE_KEYS = ("patch_size", "embed_dim", "depth", "num_heads", "img_size")
# BackboneConfig fields added after records were first written: hashed only when set
LATER_FIELDS = ("pos_embed_interpolation", "pos_embed_antialias")
# how the weights are found, not what they are: never part of an identity or a run's settings
RUNTIME_FIELDS = ("offline",)


def config_fields(config: BackboneConfig) -> dict[str, Any]:
    """The config's fields that describe the backbone (``offline`` and the like left out)."""
    return {k: v for k, v in asdict(config).items() if k not in RUNTIME_FIELDS}


def backbone_sha256(config: BackboneConfig) -> str:
    """The one backbone hash: sha256 of the weights file, or of the config of a random initialisation.

    Settings added after the first records enter a random backbone's hash only when set, so the hash
    of a config that leaves them at ``None`` is the one recorded before they existed. A weights file is
    read once per process (:func:`gaft.io.file_sha256`); a weights name is resolved first
    (:mod:`gaft.backbone.resolve`).
    """
    if config.weights is None:
        fields = {k: v for k, v in config_fields(config).items() if not (k in LATER_FIELDS and v is None)}
        return hashlib.sha256(json.dumps({"random_init": fields}, sort_keys=True).encode()).hexdigest()
    found = resolve_weights(config.weights, offline=config.offline)
    return file_sha256(resolve_weights_path(found.path))


def architecture(config: BackboneConfig) -> dict[str, int]:
    """The preset's sizes with the config's overrides, as records hold them."""
    if config.name not in PRESETS:
        raise ValueError(f"unknown backbone {config.name!r}; known backbones: {', '.join(sorted(PRESETS))}")
    sizes = {**PRESETS[config.name], **{k: v for k, v in config_fields(config).items() if k in ARCHITECTURE_KEYS and v}}
    return {key: sizes[key] for key in ARCHITECTURE_KEYS}


@dataclass(frozen=True)
class BackboneIdentity:
    """Preset, weights (file name or hub id; ``None`` = random init), hash of the values, architecture.

    ``pos_embed`` is the position-grid resize rule ``(interpolation, antialias)`` of a built backbone with
    weights (it changes the features at the working size); ``None`` when unknown or random.
    """

    name: str | None
    weights: str | None
    weights_sha256: str | None
    architecture: dict[str, int] = field(default_factory=dict)
    pos_embed: tuple[str, bool] | None = None

    @classmethod
    def of(cls, config: BackboneConfig, weights_sha256: str | None = None,
           backbone: VisionTransformer | None = None) -> BackboneIdentity:
        """The identity of ``config`` (``weights_sha256`` when already known; ``backbone`` when built)."""
        arch = architecture(config)
        rule = None
        if backbone is not None and config.weights is not None:
            rule = (backbone.pos_embed_interpolation, bool(backbone.pos_embed_antialias))
        return cls(
            name=config.name,
            weights=weights_label(config.weights) if config.weights else None,
            weights_sha256=weights_sha256 if weights_sha256 is not None else backbone_sha256(config),
            architecture=arch,
            pos_embed=rule,
        )

    @classmethod
    def from_record(cls, record: Mapping[str, Any] | None) -> BackboneIdentity:
        """Read back any of the shapes above (missing keys stay ``None``/empty)."""
        record = record or {}
        arch = record.get("architecture")
        if not isinstance(arch, Mapping):
            arch = {k: record[k] for k in ARCHITECTURE_KEYS if k in record}
        rule = record.get("pos_embed")
        return cls(
            name=record.get("name"),
            weights=record.get("weights"),
            weights_sha256=record.get("weights_sha256"),
            architecture=dict(arch),
            pos_embed=(rule["interpolation"], bool(rule["antialias"])) if isinstance(rule, Mapping) else None,
        )

    @property
    def random_init(self) -> bool:
        """No weights file named: a seeded random initialisation."""
        return self.weights is None

    def record(self) -> dict[str, Any]:
        """The record of adapter files, Stage 1 evidence, probe files and bundles."""
        return {"name": self.name, "weights": self.weights, "weights_sha256": self.weights_sha256,
                "architecture": dict(self.architecture)}

    def cache_key(self) -> dict[str, Any]:
        """What features depend on in the backbone: the feature cache's key."""
        arch = self.architecture
        key: dict[str, Any] = {"name": self.name, "weights_sha256": self.weights_sha256,
                               "img_size": int(arch["img_size"]), "depth": arch["depth"],
                               "embed_dim": arch["embed_dim"], "num_heads": arch["num_heads"]}
        if self.pos_embed is not None:  # a file's stored grid is resampled by a rule that changes the features
            key["pos_embed"] = {"interpolation": self.pos_embed[0], "antialias": bool(self.pos_embed[1])}
        return key

    def summary(self) -> dict[str, Any]:
        """The backbone as ``summary.json`` names it."""
        return {"name": self.name, "weights_sha256": self.weights_sha256}
