"""``HazardDetector``: load a detector bundle and answer, for RGB frames, hazard or not and where it looks.

    from gaft.deploy import HazardDetector
    det = HazardDetector.load("runs/deploy/detector", device="cpu")
    result = det(rgb)                      # uint8 [H, W, 3], a batch [B, H, W, 3] or a list of frames
    result.probability, result.alarm, result.heatmap

Only the runtime is imported (the ViT, the kept adapter's modules, the preprocessing, NumPy, OpenCV,
safetensors); neither Lightning nor the training code. ``det(rgb)`` preprocesses each frame with
:func:`gaft.data.preprocess.preprocess` and :func:`gaft.data.preprocess.normalize_rgb` — the function the
probe's features were made with, so its probabilities equal the deployable probe applied to the cached
features — and runs the :class:`~gaft.deploy.network.DetectorNetwork` on the batch. ``torch_module`` is the
same network behind the preprocessing written in torch (uint8 in, the graph ``gaft export --format onnx``
writes); it equals the OpenCV path exactly on downscaled crops (see :mod:`gaft.deploy.network`).

The alarm is the probe's rule: ``logit ≥ threshold``, with the threshold on the logit as the protocol
chose it (docs/method.md §9.5). ``probability`` is σ(logit); ``probability_threshold`` = σ(threshold)
for displays.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from gaft.data.preprocess import IMAGENET_MEAN, IMAGENET_STD, normalize_rgb, preprocess
from gaft.deploy.bundle import Bundle, BundleError, build_network, read_bundle
from gaft.deploy.network import DetectorModule, DetectorNetwork
from gaft.errors import UserError


class DetectorInputError(UserError, ValueError):
    """Frames the detector cannot take (not uint8 RGB, none at all); the message says what was expected."""


class DeviceError(UserError, ValueError):
    """A device this torch cannot run on (``cuda`` without a GPU or a CUDA build, an unknown name)."""


def resolve_device(device: str | torch.device) -> torch.device:
    """``device`` as a ``torch.device`` this machine has; else a one-line :class:`DeviceError`."""
    try:
        resolved = torch.device(device)
    except (RuntimeError, TypeError) as err:
        raise DeviceError(f"--device {device!r}: not a torch device (expected cpu, cuda, cuda:N or mps)") from err
    if resolved.type == "cuda":
        if not torch.cuda.is_available():
            raise DeviceError(f"--device {device}: no CUDA GPU is available to this torch "
                              f"({'a CPU-only build' if torch.version.cuda is None else 'no device visible'}); "
                              "use --device cpu")
        if resolved.index is not None and resolved.index >= torch.cuda.device_count():
            raise DeviceError(f"--device {device}: only {torch.cuda.device_count()} CUDA device(s) here")
    if resolved.type == "mps" and not (getattr(torch.backends, "mps", None) and torch.backends.mps.is_available()):
        raise DeviceError(f"--device {device}: MPS is not available here; use --device cpu")
    return resolved


@dataclass
class Detection:
    """The detector's answer for B frames (B = 1 for a single image).

    Attributes:
        probability: ``[B]`` float32, σ(logit).
        alarm: ``[B]`` bool, ``logit ≥ threshold``.
        heatmap: ``[B, h, w]`` float32 in [0, 1], the CLS rollout on the patch grid (min–max per frame).
        logit: ``[B]`` float32, the probe's score.
    """

    probability: np.ndarray
    alarm: np.ndarray
    heatmap: np.ndarray
    logit: np.ndarray

    def __len__(self) -> int:
        return int(self.probability.shape[0])


ImageInput = np.ndarray | torch.Tensor | Sequence[np.ndarray]


def _as_frames(rgb: ImageInput) -> list[np.ndarray]:
    """One uint8 [H, W, 3], a batch [B, H, W, 3] or a list of [H, W, 3] → a list of [H, W, 3] arrays."""
    if isinstance(rgb, torch.Tensor):
        rgb = rgb.detach().cpu().numpy()
    if isinstance(rgb, np.ndarray):
        frames = [rgb] if rgb.ndim == 3 else list(rgb) if rgb.ndim == 4 else None
        if frames is None:
            raise DetectorInputError(f"expected uint8 RGB [H, W, 3] or [B, H, W, 3], got shape {rgb.shape}")
    else:
        frames = [np.asarray(f) for f in rgb]
    if not frames:
        raise DetectorInputError("no frames given")
    for i, frame in enumerate(frames):
        if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
            raise DetectorInputError(f"frame {i}: expected uint8 RGB [H, W, 3], got {frame.dtype} {list(frame.shape)}")
    return frames


class HazardDetector:
    """A loaded detector bundle (see :mod:`gaft.deploy.bundle`).

    Attributes:
        threshold: alarm when the logit reaches it (on the logit, as the probe's threshold).
        probability_threshold: σ(threshold).
        threshold_rule: how the threshold was chosen: ``{"rule", "scores", "target", "measured", "warning"?}``
            (``record["probe"]["threshold_rule"]``; ``None`` for bundles of older probes);
            :func:`gaft.deploy.bundle.describe_threshold_rule` words it in one line.
        input_size: side of the square network input (pixels); crop: largest side of the bottom-centre crop.
        grid: heatmap shape (h, w); pooling: the probe's pooling; record: the bundle's ``detector.json``.
        network: the :class:`DetectorNetwork` (normalised images → logit, heatmap).
    """

    def __init__(self, network: DetectorNetwork, record: dict[str, Any], device: str | torch.device = "cpu",
                 source: Path | None = None) -> None:
        self.network = network
        self.record = record
        self.device = torch.device(device)
        self.source = source
        pre = record["preprocess"]
        self.input_size = int(pre["size"])
        self.crop = int(pre["crop"])
        self.mean = np.asarray(pre["mean"], dtype=np.float32)
        self.std = np.asarray(pre["std"], dtype=np.float32)
        self.threshold = float(record["probe"]["threshold"])
        self.probability_threshold = float(record["probe"]["probability_threshold"])
        self.threshold_rule: dict[str, Any] | None = record["probe"].get("threshold_rule")
        self.pooling = str(record["probe"]["pooling"])
        self.grid = tuple(network.grid)
        self._module: DetectorModule | None = None
        if not (np.array_equal(self.mean, IMAGENET_MEAN) and np.array_equal(self.std, IMAGENET_STD)):
            raise BundleError(f"{source}: preprocess.mean/std {self.mean.tolist()}/{self.std.tolist()} are not the "
                              "ImageNet statistics gaft normalises with (docs/method.md §3)")
        if network.backbone.img_size != self.input_size:
            raise BundleError(f"{source}: preprocess.size {self.input_size} differs from the backbone's img_size "
                              f"{network.backbone.img_size}")

    @classmethod
    def load(cls, path: str | os.PathLike | Bundle, device: str | torch.device = "cpu") -> HazardDetector:
        """Load a bundle directory (or its ``detector.safetensors``) onto ``device``.

        Every problem is a :class:`gaft.errors.UserError` with one located line: :class:`BundleError` for the
        files (records, schema, tensors, graph hashes), :class:`DeviceError` for a device not available here.
        """
        device = resolve_device(device)
        bundle = path if isinstance(path, Bundle) else read_bundle(path)
        return cls(build_network(bundle, device), bundle.record, device, bundle.source)

    def __repr__(self) -> str:
        return (f"HazardDetector({self.record['backbone']['name']}, pooling={self.pooling}, "
                f"threshold={self.threshold:.4g} (p={self.probability_threshold:.4g}), input {self.input_size} px, "
                f"device={self.device})")

    # preprocessing --------------------------------------------------------------------------------
    def preprocess(self, rgb: ImageInput) -> torch.Tensor:
        """Frames → normalised float32 ``[B, 3, S, S]`` on the detector's device (docs/method.md §3)."""
        frames = _as_frames(rgb)
        batch = np.stack([preprocess(rgb=f, size=self.input_size, crop=self.crop).rgb for f in frames])
        return torch.from_numpy(normalize_rgb(batch)).to(self.device)

    # inference ------------------------------------------------------------------------------------
    @torch.inference_mode()
    def forward_images(self, images: torch.Tensor) -> Detection:
        """The answer for normalised images ``[B, 3, S, S]`` (what :meth:`preprocess` returns)."""
        logit, heatmap = self.network(images.to(self.device))
        logit = logit.float()
        return Detection(
            probability=torch.sigmoid(logit).cpu().numpy(),
            alarm=(logit >= self.threshold).cpu().numpy(),
            heatmap=heatmap.float().cpu().numpy(),
            logit=logit.cpu().numpy(),
        )

    def __call__(self, rgb: ImageInput) -> Detection:
        """The answer for one uint8 RGB frame ``[H, W, 3]`` (B = 1), a batch ``[B, H, W, 3]`` or a list of frames."""
        return self.forward_images(self.preprocess(rgb))

    @property
    def torch_module(self) -> DetectorModule:
        """uint8 ``[B, H, W, 3]`` → ``(probability [B], heatmap [B, h, w])``, preprocessing in torch.

        :meth:`DetectorModule.with_logit` gives the exported graph's form, ``(probability, heatmap, logit)``.
        """
        if self._module is None:
            self._module = DetectorModule(self.network, self.input_size, self.crop, self.mean, self.std)
            self._module.to(self.device).eval()
        return self._module
