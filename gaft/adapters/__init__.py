"""Adapters (docs/method.md §7), one file each; importing this package registers the built-ins in ``ADAPTERS``.

``ADAPTERS.build({"name": "lora_qkv", "init_args": {"r": 16}}).inject(backbone)`` freezes the backbone,
adds the adapter in place and returns the controller (see :class:`gaft.adapters.base.Adapter`).
Third parties register more through the ``gaft.adapters`` entry-point group.
"""

from gaft.adapters.adaptformer import AdaptFormer
from gaft.adapters.base import Adapter, AdapterLayer, find_modules
from gaft.adapters.lora import LoRAAdapter, LoRALinear
from gaft.adapters.lora_qkv import LoRAQKV
from gaft.adapters.lora_qkv_mlp import LoRAQKVMLP
from gaft.adapters.registry import ADAPTERS
from gaft.adapters.vpt_deep import DeepPrompts, VPTDeep

__all__ = [
    "ADAPTERS",
    "AdaptFormer",
    "Adapter",
    "AdapterLayer",
    "DeepPrompts",
    "LoRAAdapter",
    "LoRALinear",
    "LoRAQKV",
    "LoRAQKVMLP",
    "VPTDeep",
    "find_modules",
]
