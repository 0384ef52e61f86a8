"""``adaptformer``: a parallel bottleneck beside each block's MLP (docs/method.md §7).

mlp(x) + s·up(relu(down(x))), with x the MLP's input (after ``norm2``); the sum then passes the block's
LayerScale ``ls2`` like the MLP output it sits beside. Down: Kaiming-uniform (a = √5), up and both
biases: zeros, so a fresh adapter is the frozen model.
"""

from __future__ import annotations

import math

import torch.nn.functional as F
from torch import Tensor, nn

from gaft.adapters.base import Adapter, AdapterLayer, find_modules
from gaft.adapters.registry import ADAPTERS


class AdaptFormerMLP(AdapterLayer):
    """Wraps an MLP module (``base_layer``) with a scaled bottleneck branch."""

    def __init__(self, base_layer: nn.Module, dim: int, bottleneck: int, scale: float, device=None, dtype=None):
        super().__init__()
        self.base_layer = base_layer
        self.scale = scale
        self.down = nn.Linear(dim, bottleneck, device=device, dtype=dtype)
        self.up = nn.Linear(bottleneck, dim, device=device, dtype=dtype)
        nn.init.kaiming_uniform_(self.down.weight, a=math.sqrt(5))
        nn.init.zeros_(self.down.bias)
        nn.init.zeros_(self.up.weight)
        nn.init.zeros_(self.up.bias)

    def forward(self, x: Tensor) -> Tensor:
        y = self.base_layer(x)
        if not self.enabled:
            return y
        return y + self.scale * self.up(F.relu(self.down(x)))


@ADAPTERS.register("adaptformer")
class AdaptFormer(Adapter):
    """AdaptFormer (595,200 parameters on ViT-S/14 with bottleneck 64).

    Args:
        bottleneck: width of the down projection.
        scale: s, the branch's fixed scale.
        targets: module-path suffixes of the MLPs to wrap.
    """

    def __init__(self, bottleneck: int = 64, scale: float = 0.1, targets: tuple[str, ...] = ("mlp",)) -> None:
        if bottleneck < 1:
            raise ValueError(f"bottleneck must be >= 1, got {bottleneck}")
        self.bottleneck = int(bottleneck)
        self.scale = float(scale)
        self.targets = [targets] if isinstance(targets, str) else list(targets)

    def build_layers(self, backbone: nn.Module) -> dict[str, AdapterLayer]:
        layers: dict[str, AdapterLayer] = {}
        for path in find_modules(backbone, self.targets, nn.Module):
            mlp = backbone.get_submodule(path)
            first = next((m for m in mlp.modules() if isinstance(m, nn.Linear)), None)
            if first is None:
                raise TypeError(f"adaptformer target {path!r} has no nn.Linear to read the width from")
            weight = first.weight
            layers[path] = AdaptFormerMLP(
                mlp, first.in_features, self.bottleneck, self.scale, device=weight.device, dtype=weight.dtype
            )
        return layers
