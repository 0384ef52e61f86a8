"""``vpt_deep``: deep visual prompt tuning (docs/method.md §7).

Each block gets its own ``num_prompts`` learnable tokens, inserted right after CLS and replaced at
every block (the previous block's prompt outputs are dropped). They enter through the backbone's
``prompt_provider`` hook, so the backbone's forward is not forked. Init: uniform ±sqrt(6 / (3·p² + D))
with the backbone's patch size p and width D (VPT's Xavier-style bound over the patch projection).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from gaft.adapters.base import Adapter, AdapterLayer
from gaft.adapters.registry import ADAPTERS


class DeepPrompts(AdapterLayer):
    """Per-block prompt tokens ``prompts [L, n, D]``, served to the backbone block by block."""

    def __init__(self, depth: int, num_prompts: int, dim: int, bound: float, device=None, dtype=None) -> None:
        super().__init__()
        self.prompts = nn.Parameter(torch.empty(depth, num_prompts, dim, device=device, dtype=dtype))
        nn.init.uniform_(self.prompts, -bound, bound)

    def forward(self, block_index: int, tokens: Tensor) -> Tensor | None:
        """Prompt tokens ``[B, n, D]`` for block ``block_index``; ``None`` when disabled."""
        if not self.enabled:
            return None
        return self.prompts[block_index].to(tokens.dtype).expand(tokens.shape[0], -1, -1)


@ADAPTERS.register("vpt_deep")
class VPTDeep(Adapter):
    """Deep VPT: ``num_prompts`` tokens per block (46,080 parameters on ViT-S/14 with 10)."""

    def __init__(self, num_prompts: int = 10) -> None:
        if num_prompts < 1:
            raise ValueError(f"num_prompts must be >= 1, got {num_prompts}")
        self.num_prompts = int(num_prompts)

    def build_layers(self, backbone: nn.Module) -> dict[str, AdapterLayer]:
        for attr in ("prompt_provider", "blocks", "patch_size", "embed_dim"):
            if not hasattr(backbone, attr):
                raise TypeError(f"vpt_deep needs a backbone with a {attr!r} attribute (gaft's VisionTransformer)")
        if backbone.prompt_provider is not None:
            raise RuntimeError("the backbone already has a prompt provider; remove that adapter first")
        patch, dim = backbone.patch_size, backbone.embed_dim
        bound = math.sqrt(6.0 / (3 * patch * patch + dim))
        ref = backbone.cls_token
        prompts = DeepPrompts(len(backbone.blocks), self.num_prompts, dim, bound, device=ref.device, dtype=ref.dtype)
        return {"prompt_provider": prompts}
