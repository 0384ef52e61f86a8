"""LightningModules (layer 4): Stage 1 geo-anchored adaptation, and its losses as pure functions."""

from gaft.modules.callbacks import AdapterCheckpoint, adapter_path
from gaft.modules.losses import geo_loss, kl_loss, warmup_cosine
from gaft.modules.quiet import silence_lightning_tips
from gaft.modules.stage1 import GeoAnchoredAdaptation, NonFiniteLossError

silence_lightning_tips()

__all__ = [
    "AdapterCheckpoint",
    "GeoAnchoredAdaptation",
    "NonFiniteLossError",
    "adapter_path",
    "geo_loss",
    "kl_loss",
    "warmup_cosine",
]
