"""LoRA: the shared layer and adapter behind ``lora_qkv`` and ``lora_qkv_mlp`` (docs/method.md §7).

y = W x + b + α·B A x, A ``[r, in]`` Kaiming-uniform (a = √5), B ``[out, r]`` zeros, so a fresh
adapter is the frozen model. ``alpha_mode: absolute`` uses α as given (the paper's 0.5);
``alpha_mode: ratio`` uses α / r (peft's convention).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gaft.adapters.base import Adapter, AdapterLayer, find_modules

ALPHA_MODES = ("absolute", "ratio")


def lora_scaling(alpha: float, r: int, alpha_mode: str) -> float:
    """The factor in front of B A."""
    if alpha_mode not in ALPHA_MODES:
        raise ValueError(f"alpha_mode must be one of {', '.join(ALPHA_MODES)}, got {alpha_mode!r}")
    return float(alpha) if alpha_mode == "absolute" else float(alpha) / r


class LoRALinear(AdapterLayer):
    """``nn.Linear`` wrapper adding a low-rank update; can merge it into the base weight and back."""

    def __init__(self, base_layer: nn.Linear, r: int, scaling: float) -> None:
        super().__init__()
        if r < 1:
            raise ValueError(f"LoRA rank r must be >= 1, got {r}")
        self.base_layer = base_layer
        self.r = r
        self.scaling = scaling
        weight = base_layer.weight
        self.lora_A = nn.Parameter(torch.empty(r, base_layer.in_features, device=weight.device, dtype=weight.dtype))
        self.lora_B = nn.Parameter(torch.zeros(base_layer.out_features, r, device=weight.device, dtype=weight.dtype))
        nn.init.kaiming_uniform_(self.lora_A, a=math.sqrt(5))
        self.merged = False

    def delta_weight(self) -> Tensor:
        """α·B A, ``[out, in]``."""
        return self.scaling * (self.lora_B @ self.lora_A)

    def forward(self, x: Tensor) -> Tensor:
        y = self.base_layer(x)
        if self.enabled == self.merged:
            return y  # enabled and merged: W already holds the update; disabled and unmerged: plain W
        delta = self.scaling * F.linear(F.linear(x, self.lora_A), self.lora_B)
        return y + delta if self.enabled else y - delta  # disabled while merged: take the update out

    @torch.no_grad()
    def merge(self) -> None:
        if not self.merged:
            self.base_layer.weight += self.delta_weight().to(self.base_layer.weight.dtype)
            self.merged = True

    @torch.no_grad()
    def unmerge(self) -> None:
        if self.merged:
            self.base_layer.weight -= self.delta_weight().to(self.base_layer.weight.dtype)
            self.merged = False

    def extra_repr(self) -> str:
        return f"r={self.r}, scaling={self.scaling:g}, merged={self.merged}"


class LoRAAdapter(Adapter):
    """LoRA on every ``nn.Linear`` whose path ends with one of ``targets`` (e.g. ``attn.qkv``).

    Args:
        targets: module-path suffixes inside the backbone; each must match at least one linear layer.
        r: rank.
        alpha: update scale.
        alpha_mode: ``absolute`` (scale = α) or ``ratio`` (scale = α / r).
    """

    def __init__(
        self,
        targets: Sequence[str] = ("attn.qkv",),
        r: int = 32,
        alpha: float = 0.5,
        alpha_mode: str = "absolute",
    ) -> None:
        if isinstance(targets, str):
            targets = [targets]
        if not targets:
            raise ValueError("LoRA needs at least one target module")
        self.targets = list(targets)
        self.r = int(r)
        self.scaling = lora_scaling(alpha, self.r, alpha_mode)

    def build_layers(self, backbone: nn.Module) -> dict[str, AdapterLayer]:
        paths = find_modules(backbone, self.targets, nn.Linear)
        return {path: LoRALinear(backbone.get_submodule(path), self.r, self.scaling) for path in paths}

    mergeable = True

    def merge(self) -> None:
        """Fold α·B A into the frozen weights (for export); outputs are unchanged."""
        for layer in self.layers.values():
            layer.merge()

    def unmerge(self) -> None:
        """Take the update back out of the weights, so training can go on."""
        for layer in self.layers.values():
            layer.unmerge()

    @property
    def merged(self) -> bool:
        return any(layer.merged for layer in self.layers.values())
