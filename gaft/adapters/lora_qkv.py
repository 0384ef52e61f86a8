"""``lora_qkv``: LoRA on each block's fused ``attn.qkv`` (384 → 1152 on ViT-S/14; 589,824 parameters at r = 32)."""

from __future__ import annotations

from collections.abc import Sequence

from gaft.adapters.lora import LoRAAdapter
from gaft.adapters.registry import ADAPTERS


@ADAPTERS.register("lora_qkv")
class LoRAQKV(LoRAAdapter):
    """LoRA on the attention's fused query-key-value projection (GAFT ``qkv``, Sup-LoRA QKV)."""

    def __init__(
        self,
        r: int = 32,
        alpha: float = 0.5,
        alpha_mode: str = "absolute",
        targets: Sequence[str] = ("attn.qkv",),
    ) -> None:
        super().__init__(targets=targets, r=r, alpha=alpha, alpha_mode=alpha_mode)
