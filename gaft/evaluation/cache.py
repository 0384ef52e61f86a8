"""On-disk cache of Stage-2 feature tables (docs/method.md §9: features are computed once per backbone).

An entry is keyed by the sha256 of a JSON record of everything the features depend on: the
backbone (weights hash, preset, working size), the adapter file (its sha256, or ``"none"``), the
pooling, the hazard set (manifest fingerprint) and the augmentation and preprocessing settings.
``DIR/<key>.npz`` is a feature file (:mod:`gaft.evaluation.features`) and ``DIR/<key>.json`` the
record that made it, for people; both are written atomically, the record last, so an entry counts
only once it is complete. The method name and run index are not part of the key: a control or a
second method with the same backbone reuses the entry.
"""

from __future__ import annotations

import hashlib
import json
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from gaft.evaluation.features import FeatureFileError, FeatureTable, load_features, save_features
from gaft.io import atomic_write

CACHE_FORMAT = 1


def cache_key(record: Mapping[str, Any]) -> str:
    """Key of a cache entry: sha256 of the canonical JSON of ``record`` (sorted keys) and the cache format."""
    text = json.dumps({"cache_format": CACHE_FORMAT, **record}, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


class FeatureCache:
    """Feature tables by key in one folder (created on first write)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    def path(self, key: str) -> Path:
        return self.root / f"{key}.npz"

    def record_path(self, key: str) -> Path:
        return self.root / f"{key}.json"

    def __contains__(self, key: str) -> bool:
        return self.path(key).is_file() and self.record_path(key).is_file()

    def get(self, key: str, frame_id: np.ndarray | None = None) -> FeatureTable | None:
        """The cached table, or ``None`` when missing, unreadable or (with ``frame_id``) of other rows.

        A bad entry is a miss with a warning, never an error: it is recomputed and overwritten.
        """
        if key not in self:
            return None
        try:
            table = load_features(self.path(key))
        except FeatureFileError as err:
            warnings.warn(f"feature cache entry {self.path(key)} is unreadable and will be recomputed: {err}",
                          stacklevel=2)
            return None
        if frame_id is not None and (len(table) != len(frame_id) or (table.frame_id != frame_id).any()):
            warnings.warn(f"feature cache entry {self.path(key)} lists other rows than the hazard set; recomputing",
                          stacklevel=2)
            return None
        return table

    def put(self, key: str, table: FeatureTable, record: Mapping[str, Any]) -> Path:
        """Store ``table`` under ``key`` with the ``record`` the key was made from; returns the .npz path."""
        path = save_features(self.path(key), table)
        atomic_write(self.record_path(key), json.dumps({"cache_format": CACHE_FORMAT, **record}, indent=2,
                                                       sort_keys=True) + "\n")
        return path
