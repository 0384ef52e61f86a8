"""The Stage-2 hazard set as a LightningDataModule: originals and the fixed variants of positives.

Rows are the manifest's frames in manifest order, then, for each positive in manifest order, its
``variants`` augmented copies (variant ``v`` of frame ``f`` has frame id ``f#augVV`` and source ``f``).
A batch holds ``image`` [B, 3, size, size] (normalised) and ``index`` [B], the row index; the per-row
metadata (frame id, label, scenario, source, is_augmented, sequence) stays in the data module and is
looked up by index, so rows gathered from several processes are matched to it without sending strings.

Pixels of a variant: :func:`gaft.data.augment.augment` on the full frame, then the shared
:func:`gaft.data.preprocess.preprocess`, then :func:`gaft.data.preprocess.normalize_rgb`.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from typing import Any

import lightning.pytorch as pl
import numpy as np
import torch
from torch import Tensor
from torch.utils.data import DataLoader, Dataset

from gaft.data.augment import AugmentConfig, augment, variant_id
from gaft.data.hazard import MANIFEST_NAME, HazardManifest, ManifestError, ManifestProblem
from gaft.data.preprocess import normalize_rgb, preprocess


@dataclass(frozen=True)
class HazardRows:
    """Per-row metadata of the served set (originals first, then variants), NumPy arrays of length N."""

    manifest_row: np.ndarray  # [N] int, row of the manifest the pixels come from
    variant: np.ndarray  # [N] int, variant index, -1 for originals
    frame_id: np.ndarray  # [N] str
    label: np.ndarray  # [N] int8
    scenario: np.ndarray  # [N] str, "" for normals
    source: np.ndarray  # [N] str, frame id of the original
    is_augmented: np.ndarray  # [N] bool
    sequence: np.ndarray | None  # [N] str, None when the manifest has no sequences

    def __len__(self) -> int:
        return int(self.frame_id.shape[0])


def hazard_rows(manifest: HazardManifest, variants: int) -> HazardRows:
    """Rows of ``manifest`` plus ``variants`` variants of every positive (docs/method.md §9: positives only)."""
    n = len(manifest)
    label = manifest.labels  # [n]
    frame_id = np.array([r.frame_id for r in manifest.rows], dtype=str)
    scenario = np.array([r.scenario for r in manifest.rows], dtype=str)
    sequence = np.array([r.sequence for r in manifest.rows], dtype=str)
    pos = np.flatnonzero(label == 1)
    src_row = np.concatenate([np.arange(n), np.repeat(pos, variants)])  # [N]
    variant = np.concatenate([np.full(n, -1), np.tile(np.arange(variants), len(pos))])  # [N]
    aug = variant >= 0
    ids = frame_id[src_row].astype(object)
    ids[aug] = [variant_id(f, int(v)) for f, v in zip(frame_id[src_row[aug]], variant[aug])]
    return HazardRows(
        manifest_row=src_row,
        variant=variant,
        frame_id=ids.astype(str),
        label=label[src_row].astype(np.int8),
        scenario=scenario[src_row],
        source=frame_id[src_row],
        is_augmented=aug,
        sequence=sequence[src_row] if (sequence != "").any() else None,
    )


def variant_id_collisions(manifest: HazardManifest, rows: HazardRows) -> list[ManifestProblem]:
    """Frames of ``manifest`` whose id is also the id of a variant row (``f#augVV``), one problem each.

    Rows are matched by frame id (features, splits, caches), so such a frame and the variant would be
    confused; the feature file would refuse the repeated id only after the whole extraction.
    """
    original = rows.frame_id[~rows.is_augmented]  # [n], manifest order
    variants = np.flatnonzero(rows.is_augmented)
    clash = np.isin(original, rows.frame_id[variants])
    if not clash.any():
        return []
    by_id = {rows.frame_id[i]: i for i in variants}
    name = str(manifest.root / MANIFEST_NAME)
    problems = []
    for m in np.flatnonzero(clash):
        frame_id = str(original[m])
        v = by_id[frame_id]
        source = manifest.rows[int(rows.manifest_row[v])]
        problems.append(ManifestProblem(
            name, manifest.rows[m].line, f"frame_id {frame_id!r} is the id of variant {int(rows.variant[v])} of "
                                         f"frame {source.frame_id!r} (line {source.line}); ids ending in '#augNN' "
                                         "are the variants' ids: rename the frame"))
    return problems


def manifest_fingerprint(manifest: HazardManifest) -> str:
    """sha256 of the manifest text and each listed file's size and modification time.

    Size and mtime instead of pixel hashes keep this cheap on thousands of frames; rewriting an
    image changes its mtime, so a cache keyed by this is never stale (a plain copy only costs a miss).
    """
    digest = hashlib.sha256((manifest.root / MANIFEST_NAME).read_bytes())
    for row in manifest.rows:
        stat = (manifest.root / row.path).stat()
        digest.update(f"\x00{row.path}\x00{stat.st_size}\x00{stat.st_mtime_ns}".encode())
    return digest.hexdigest()


class HazardDataset(Dataset):
    """Rows of a hazard set: ``image`` [3, S, S] normalised and ``index`` (the row, for gathering)."""

    def __init__(
        self,
        manifest: HazardManifest,
        rows: HazardRows,
        augment_seed: int = 0,
        augment_config: AugmentConfig | None = None,
        size: int = 224,
        crop: int = 448,
    ) -> None:
        self.manifest = manifest
        self.rows = rows
        self.augment_seed = augment_seed
        self.augment_config = augment_config or AugmentConfig()
        self.size = size
        self.crop = crop

    def __len__(self) -> int:
        return len(self.rows)

    def image(self, index: int) -> np.ndarray:
        """Row ``index`` as uint8 RGB [size, size, 3] after augmentation (variants) and preprocessing."""
        m = int(self.rows.manifest_row[index])
        rgb = self.manifest.read_rgb(m)  # [H, W, 3] uint8, the full frame
        v = int(self.rows.variant[index])
        if v >= 0:
            rgb = augment(rgb, self.rows.source[index], v, self.augment_seed, self.augment_config)
        return preprocess(rgb=rgb, size=self.size, crop=self.crop).rgb

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        return {"index": torch.tensor(index, dtype=torch.long),
                "image": torch.from_numpy(normalize_rgb(self.image(index)))}  # [3, size, size]


class HazardDataModule(pl.LightningDataModule):
    """Hazard set (docs/method.md §2.2) for the test and predict loops: originals and variants of positives.

    Args:
        root: folder with ``manifest.csv`` (``path,label,scenario[,sequence][,frame_id]``).
        batch_size: images per batch.
        num_workers: DataLoader worker processes.
        variants: augmented variants per positive frame (docs/method.md §9: 20).
        augment_seed: seed of the variants; variant ``v`` of frame ``f`` depends on (seed, f, v) only.
        size: side of the preprocessed image (must equal the backbone's ``img_size``).
        crop: largest side of the bottom-centre square crop.
        allow_outside_root: accept manifest paths that leave ``root`` (absolute, ``..``, a symlink out),
            for a shared image store.
    """

    def __init__(
        self,
        root: str,
        batch_size: int = 32,
        num_workers: int = 0,
        variants: int = 20,
        augment_seed: int = 0,
        size: int = 224,
        crop: int = 448,
        allow_outside_root: bool = False,
    ) -> None:
        super().__init__()
        if variants < 0 or batch_size < 1 or num_workers < 0:
            raise ValueError(
                f"HazardDataModule needs variants >= 0, batch_size >= 1, num_workers >= 0; got variants={variants}, "
                f"batch_size={batch_size}, num_workers={num_workers}"
            )
        self.root = root
        self.batch_size = batch_size
        self.num_workers = num_workers
        self.variants = variants
        self.augment_seed = augment_seed
        self.size = size
        self.crop = crop
        self.allow_outside_root = bool(allow_outside_root)
        self.augment_config = AugmentConfig(variants=max(variants, 1))
        self.manifest: HazardManifest | None = None
        self.dataset: HazardDataset | None = None
        self._fingerprint: str | None = None

    def setup(self, stage: str | None = None) -> None:
        """Validate the manifest (every problem, with file and line, before any compute) and index the rows."""
        if self.dataset is not None:
            return
        manifest = HazardManifest.load(self.root, allow_outside_root=self.allow_outside_root)
        rows = hazard_rows(manifest, self.variants)
        problems = variant_id_collisions(manifest, rows)
        if problems:
            raise ManifestError(problems)
        self.manifest = manifest
        self.dataset = HazardDataset(self.manifest, rows, self.augment_seed, self.augment_config, self.size, self.crop)

    @property
    def rows(self) -> HazardRows:
        return self._require().rows

    def _require(self) -> HazardDataset:
        if self.dataset is None:
            raise RuntimeError("HazardDataModule.setup() has not run yet")
        return self.dataset

    def fingerprint(self) -> str:
        """sha256 of the manifest and its files (see :func:`manifest_fingerprint`)."""
        self._require()
        if self._fingerprint is None:
            self._fingerprint = manifest_fingerprint(self.manifest)
        return self._fingerprint

    def cache_settings(self) -> dict[str, Any]:
        """What the served pixels depend on: the dataset, the augmentation and the preprocessing."""
        config = asdict(self.augment_config)
        config["variants"] = self.variants
        return {
            "manifest": self.fingerprint(),
            "augment": {"seed": int(self.augment_seed), **json.loads(json.dumps(config))},
            "preprocess": {"size": int(self.size), "crop": int(self.crop)},
        }

    def _loader(self) -> DataLoader:
        return DataLoader(
            self._require(),
            batch_size=self.batch_size,
            shuffle=False,
            num_workers=self.num_workers,
            persistent_workers=False,
            pin_memory=torch.cuda.is_available(),
        )

    def test_dataloader(self) -> DataLoader:
        return self._loader()

    def predict_dataloader(self) -> DataLoader:
        return self._loader()


class LabelledRows(Dataset):
    """Rows ``indices`` of a hazard dataset with their labels: ``image`` [3, S, S], ``label`` [] float, ``index``."""

    def __init__(self, dataset: HazardDataset, indices: np.ndarray) -> None:
        self.dataset = dataset
        self.indices = np.asarray(indices, dtype=np.int64)
        self.labels = torch.as_tensor(dataset.rows.label[self.indices], dtype=torch.float32)

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, item: int) -> dict[str, Tensor]:
        out = self.dataset[int(self.indices[item])]
        out["label"] = self.labels[item]
        return out


__all__ = ["HazardDataModule", "HazardDataset", "HazardRows", "LabelledRows", "hazard_rows", "manifest_fingerprint",
           "variant_id_collisions"]

