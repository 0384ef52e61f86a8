"""The deployable probe's files, as ``gaft probe fit`` writes them and ``gaft export`` reads them.

``DIR/probe.safetensors`` (float32 tensors; the JSON below also in the header metadata ``gaft``)::

    weight [D]   folded weights:   logit(h) = h · weight + bias, h the pooled feature (docs/method.md §9.1)
    bias   [1]   folded bias
    mean   [D]   the standardisation folded in (the training rows' mean and population std, §9.2),
    std    [D]   kept for inspection; scoring uses weight and bias only

``DIR/probe.json``::

    {"format": "gaft-probe", "version": 1,
     "pooling": "rollout", "dim": 384,
     "threshold": -1.234, "alarm": "logit >= threshold", "threshold_by": "loso" | "cv",
     "estimate": {"f2", "recall", "precision", "tp", "fp", "fn", "tn", "scored_originals", "per_held_out": [...],
                  "train_f2", "beta", "threshold_by"},
     "training": {"probe": {...ProbeConfig...}, "protocol": {"seed", "folds", "beta", "normal_split_by"},
                  "counts": {"positives": {...}, "normals", "variants"}, "rows"},
     "preprocess": {"size": 224, "crop": 448},
     "provenance": {"backbone": {"name", "weights", "weights_sha256", "architecture"},
                    "adapter": {"file", "sha256", "spec", "num_parameters"} | null,
                    "hazard": {"root", "manifest_sha256", "augment"}, "gaft_version", "date"}}

Both files are written atomically, the JSON last.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save as save_safetensors_bytes

from gaft.errors import UserError
from gaft.io import atomic_write
from gaft.records import format_problem

FORMAT = "gaft-probe"
VERSION = 1
WEIGHTS_FILE = "probe.safetensors"
RECORD_FILE = "probe.json"
METADATA_KEY = "gaft"
REQUIRED_KEYS = ("pooling", "dim", "threshold", "threshold_by", "estimate", "preprocess", "provenance")


class ProbeFileError(UserError, ValueError):
    """A probe file that cannot be read; the message names the file and the key."""


@dataclass
class ProbeFile:
    """A read deployable probe: folded ``weight [D]`` and ``bias``, its threshold and its record."""

    weight: np.ndarray
    bias: float
    mean: np.ndarray | None
    std: np.ndarray | None
    record: dict[str, Any]
    source: Path

    @property
    def threshold(self) -> float:
        return float(self.record["threshold"])

    @property
    def pooling(self) -> str:
        return str(self.record["pooling"])

    @property
    def provenance(self) -> dict[str, Any]:
        return dict(self.record["provenance"])

    def scores(self, features: np.ndarray) -> np.ndarray:
        """Logits of feature rows ``[N, D]`` → ``[N]`` float32."""
        return (np.asarray(features, dtype=np.float32) @ self.weight + np.float32(self.bias)).astype(np.float32)


def save_probe(
    directory: str | os.PathLike,
    weight: np.ndarray,
    bias: float,
    record: Mapping[str, Any],
    mean: np.ndarray | None = None,
    std: np.ndarray | None = None,
) -> Path:
    """Write ``DIRECTORY/probe.safetensors`` and ``probe.json``; returns the directory."""
    missing = [k for k in REQUIRED_KEYS if k not in record]
    if missing:
        raise ValueError(f"probe record lacks {', '.join(missing)}")
    directory = Path(directory)
    full = {"format": FORMAT, "version": VERSION, "alarm": "logit >= threshold", **dict(record)}
    text = json.dumps(full, indent=2, default=str)
    tensors = {"weight": torch.as_tensor(np.asarray(weight, dtype=np.float32)).contiguous(),
               "bias": torch.tensor([bias], dtype=torch.float32)}
    if mean is not None and std is not None:
        tensors["mean"] = torch.as_tensor(np.asarray(mean, dtype=np.float32)).contiguous()
        tensors["std"] = torch.as_tensor(np.asarray(std, dtype=np.float32)).contiguous()
    directory.mkdir(parents=True, exist_ok=True)
    atomic_write(directory / WEIGHTS_FILE, save_safetensors_bytes(tensors, metadata={METADATA_KEY: text}))
    atomic_write(directory / RECORD_FILE, text + "\n")
    return directory


def load_probe(path: str | os.PathLike) -> ProbeFile:
    """Read a probe (its directory, ``probe.safetensors`` or ``probe.json``); errors name the file and key."""
    path = Path(path)
    weights = path / WEIGHTS_FILE if path.is_dir() else path.with_suffix(".safetensors")
    if not weights.is_file():
        raise ProbeFileError(f"{path}: no deployable probe here (expected {weights}; write one with 'gaft probe fit')")
    try:
        with safe_open(str(weights), framework="pt", device="cpu") as handle:
            metadata = handle.metadata() or {}
            tensors = {key: handle.get_tensor(key) for key in handle.keys()}
    except (SafetensorError, OSError, ValueError) as err:
        raise ProbeFileError(f"{weights}: not a readable safetensors file ({err})") from err
    side = weights.with_suffix(".json")
    try:
        record, source = (json.loads(side.read_text()), side) if side.is_file() else \
            (json.loads(metadata.get(METADATA_KEY, "null")), weights)
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ProbeFileError(f"record of {weights} is not valid JSON ({err})") from err
    problem = format_problem(record, source, "probe", FORMAT, VERSION, REQUIRED_KEYS)
    if problem:
        raise ProbeFileError(problem)
    if "weight" not in tensors or "bias" not in tensors:
        raise ProbeFileError(f"{weights}: tensors 'weight' and 'bias' expected, found {sorted(tensors)}")
    weight = tensors["weight"].float().numpy()
    if weight.shape != (int(record["dim"]),):
        raise ProbeFileError(f"{weights}: 'weight' has shape {list(weight.shape)}, the record says dim {record['dim']}")
    mean = tensors["mean"].numpy() if "mean" in tensors else None
    std = tensors["std"].numpy() if "std" in tensors else None
    return ProbeFile(weight=weight, bias=float(tensors["bias"].reshape(-1)[0]), mean=mean, std=std, record=record,
                     source=weights)
