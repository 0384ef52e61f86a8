"""The detector as torch modules: normalised images → (logit, heatmap), and uint8 RGB → (probability, heatmap).

:class:`DetectorNetwork` is the exported model: the (merged or adapted) backbone run with attention, the
CLS rollout of docs/method.md §6, the pooling of §9.1 and the deployable probe's folded affine map
``logit = h · weight + bias``. It returns the heatmap on the patch grid: the rollout's per-image min–max
normalisation R, in [0, 1], not upsampled.

:class:`DetectorModule` puts the preprocessing of docs/method.md §3 in front of it, in torch, so that one
graph goes from camera pixels to the answer (the ONNX export): the bottom-centre square crop, the resize,
the rounding to uint8 levels and the ImageNet normalisation. The resize is OpenCV's ``INTER_AREA`` written
as a matrix: for a crop of side c resized to s, ``out = A · crop · Aᵀ`` per channel with ``A [s, c]`` the
weights ``cv2.resize`` itself applies (read off by resizing an identity), so a downscale reproduces
:func:`gaft.data.preprocess.preprocess` exactly: OpenCV rounds an integer-factor downscale half up and
any other downscale half to even, and the module does the same. An enlargement (crop smaller than s)
is computed by OpenCV in fixed point and differs by at most one grey level in a few % of the pixels.
The matrices depend on the input's height and width, which are fixed in an exported graph (batch is
dynamic) and cached per size in eager mode.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
from torch import Tensor, nn

from gaft.backbone import attention_rollout
from gaft.camera import crop_box
from gaft.heads.pooling import POOLING_MODES, pool_features


def area_resize_matrix(side: int, size: int) -> np.ndarray:
    """``A [size, side]`` float32 with ``A · X · Aᵀ`` = ``cv2.resize(X, (size, size), INTER_AREA)`` for float X."""
    if side == size:
        return np.eye(size, dtype=np.float32)
    # resizing only the height of an identity reads off the per-axis weights (the area resize is separable)
    return cv2.resize(np.eye(side, dtype=np.float32), (side, size), interpolation=cv2.INTER_AREA)


class DetectorNetwork(nn.Module):
    """Normalised images ``[B, 3, S, S]`` → ``(logit [B], heatmap [B, h, w])``.

    Args:
        backbone: the ViT (LoRA merged into its weights; VPT prompts or AdaptFormer branches in place).
        weight: ``[D]`` folded probe weights; ``bias``: folded bias (``[1]``).
        pooling: ``rollout``, ``mean`` or ``cls`` (the probe's features); the heatmap is the rollout in every case.
    """

    def __init__(self, backbone: nn.Module, weight: Tensor, bias: Tensor, pooling: str = "rollout") -> None:
        super().__init__()
        if pooling not in POOLING_MODES:
            raise ValueError(f"unknown pooling {pooling!r}; expected one of {', '.join(POOLING_MODES)}")
        if weight.shape != (backbone.embed_dim,):
            raise ValueError(f"probe weight has shape {tuple(weight.shape)}, the backbone's width is "
                             f"{backbone.embed_dim}")
        self.backbone = backbone
        self.pooling = pooling
        self.register_buffer("probe_weight", weight.detach().float().clone())  # [D]
        self.register_buffer("probe_bias", bias.detach().float().reshape(1).clone())  # [1]

    @property
    def grid(self) -> tuple[int, int]:
        return tuple(self.backbone.grid_size)

    def forward(self, images: Tensor) -> tuple[Tensor, Tensor]:
        out = self.backbone(images, return_attention=True)
        a, heatmap = attention_rollout(out.attentions, out.num_prefix_tokens, self.backbone.grid_size, out_size=None)
        features = pool_features(out.cls.float(), out.patches.float(), a, self.pooling)  # [B, D]
        logit = features @ self.probe_weight + self.probe_bias  # [B]
        return logit, heatmap


class DetectorModule(nn.Module):
    """uint8 RGB ``[B, H, W, 3]`` → ``(probability [B], heatmap [B, h, w])``, preprocessing included.

    With ``logit=True`` (the exported graph) it returns ``(probability, heatmap, logit [B])``: the
    probability σ(logit) saturates to exactly 0 or 1 in float32 beyond |logit| ≈ 17, the logit does not,
    and the alarm rule is on the logit.

    Args:
        network: the :class:`DetectorNetwork`.
        size: side of the network input; crop: largest side of the bottom-centre square crop.
        mean, std: the per-channel normalisation (RGB order).
        logit: also return the logit.
    """

    def __init__(self, network: DetectorNetwork, size: int, crop: int, mean, std, logit: bool = False) -> None:
        super().__init__()
        self.network = network
        self.logit = bool(logit)
        self.size = int(size)
        self.crop = int(crop)
        self.register_buffer("mean", torch.as_tensor(mean, dtype=torch.float32).reshape(1, 3, 1, 1))
        self.register_buffer("std", torch.as_tensor(std, dtype=torch.float32).reshape(1, 3, 1, 1))
        self._matrices: dict[tuple[int, str], Tensor] = {}

    def _matrix(self, side: int, device: torch.device) -> Tensor:
        key = (side, str(device))
        if key not in self._matrices:
            self._matrices[key] = torch.from_numpy(area_resize_matrix(side, self.size)).to(device)
        return self._matrices[key]

    def images(self, rgb: Tensor) -> Tensor:
        """uint8 ``[B, H, W, 3]`` → normalised float32 ``[B, 3, S, S]`` (docs/method.md §3, in torch)."""
        if rgb.ndim != 4 or rgb.shape[-1] != 3:
            raise ValueError(f"expected uint8 RGB images [B, H, W, 3], got shape {tuple(rgb.shape)}")
        height, width = int(rgb.shape[1]), int(rgb.shape[2])
        box = crop_box(height, width, size=self.size, crop=self.crop)
        x = rgb[:, box.y0 : box.y0 + box.side, box.x0 : box.x0 + box.side, :].permute(0, 3, 1, 2).float()
        if box.side != self.size:
            A = self._matrix(box.side, x.device)  # [S, c]
            x = torch.matmul(torch.matmul(A, x), A.T)  # [B, 3, S, S]
            # cv2 rounds to uint8: half up for an integer factor (its fast path), else half to even
            x = torch.floor(x + 0.5) if box.side % self.size == 0 else torch.round(x)
            x = x.clamp(0.0, 255.0)
        return (x / 255.0 - self.mean) / self.std

    def with_logit(self) -> DetectorModule:
        """The same module (shared network and buffers) returning ``(probability, heatmap, logit)``."""
        module = DetectorModule(self.network, self.size, self.crop, self.mean.flatten().tolist(),
                                self.std.flatten().tolist(), logit=True)
        return module.to(self.mean.device).eval()

    def forward(self, rgb: Tensor) -> tuple[Tensor, ...]:
        logit, heatmap = self.network(self.images(rgb))
        return (torch.sigmoid(logit), heatmap, logit) if self.logit else (torch.sigmoid(logit), heatmap)
