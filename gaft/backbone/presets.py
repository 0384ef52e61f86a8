"""Backbone presets in the project's one :class:`~gaft.registry.Registry` (``BACKBONES``).

A preset is a factory of :class:`~gaft.backbone.vit.VisionTransformer` constructor arguments:
``BACKBONES.build("dinov2_vits14", depth=1)`` gives them with an override. Third-party presets
register under the entry-point group ``gaft.backbones``. ``PRESETS`` is the read-only mapping view
(name → arguments) the rest of gaft reads.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from functools import partial
from typing import Any

from gaft.registry import Registry

BACKBONES = Registry("backbone", "gaft.backbones")

_VITS14 = {"patch_size": 14, "embed_dim": 384, "depth": 12, "num_heads": 6}
_VITB14 = {"patch_size": 14, "embed_dim": 768, "depth": 12, "num_heads": 12}
_VITL14 = {"patch_size": 14, "embed_dim": 1024, "depth": 24, "num_heads": 16}
_TINY = {"patch_size": 14, "embed_dim": 32, "depth": 2, "num_heads": 2, "layerscale_init": 1.0}
# the release's sizes (LayerScale in every block; weights carry a 37×37 position grid, 518 px); the
# ``_reg`` models add 4 register tokens after CLS
_BUILTIN: dict[str, dict[str, Any]] = {
    "dinov2_vits14": _VITS14,
    "dinov2_vitb14": _VITB14,
    "dinov2_vitl14": _VITL14,
    "dinov2_vits14_reg": {**_VITS14, "num_register_tokens": 4},
    "dinov2_vitb14_reg": {**_VITB14, "num_register_tokens": 4},
    "dinov2_vitl14_reg": {**_VITL14, "num_register_tokens": 4},
    # CPU-test size; LayerScale starts at 1 so that random blocks are far from the identity
    "tiny": _TINY,
    "tiny_reg": {**_TINY, "num_register_tokens": 4},
    # compact sizes that `gaft pretrain` trains from scratch (docs/method.md §16): the demo's stand-in for
    # DINOv2 and a small backbone for an embedded robot computer
    "compact_xs14": {"patch_size": 14, "embed_dim": 96, "depth": 4, "num_heads": 3, "layerscale_init": 0.1},
    "compact_s14": {"patch_size": 14, "embed_dim": 192, "depth": 6, "num_heads": 3, "layerscale_init": 0.1},
}
for _name, _kwargs in _BUILTIN.items():
    BACKBONES.add(_name, partial(dict, **_kwargs))


class _Presets(Mapping[str, dict[str, Any]]):
    """name → constructor arguments, read from ``BACKBONES`` (a fresh dict per lookup)."""

    def __getitem__(self, name: str) -> dict[str, Any]:
        if name not in BACKBONES:
            raise KeyError(name)
        return dict(BACKBONES.get(name)())

    def __contains__(self, name: object) -> bool:
        return isinstance(name, str) and name in BACKBONES

    def __iter__(self) -> Iterator[str]:
        return iter(BACKBONES.names())

    def __len__(self) -> int:
        return len(BACKBONES.names())


PRESETS: Mapping[str, dict[str, Any]] = _Presets()
