"""``lora_qkv_mlp``: LoRA on ``attn.qkv``, ``mlp.fc1`` and ``mlp.fc2``, not ``attn.proj``.

2,064,384 parameters on ViT-S/14 at r = 32.
"""

from __future__ import annotations

from collections.abc import Sequence

from gaft.adapters.lora import LoRAAdapter
from gaft.adapters.registry import ADAPTERS


@ADAPTERS.register("lora_qkv_mlp")
class LoRAQKVMLP(LoRAAdapter):
    """LoRA on the attention's qkv and both MLP layers (GAFT ``qkv_mlp``, Sup-LoRA QKV+MLP)."""

    def __init__(
        self,
        r: int = 32,
        alpha: float = 0.5,
        alpha_mode: str = "absolute",
        targets: Sequence[str] = ("attn.qkv", "mlp.fc1", "mlp.fc2"),
    ) -> None:
        super().__init__(targets=targets, r=r, alpha=alpha, alpha_mode=alpha_mode)
