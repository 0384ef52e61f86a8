"""Pretraining data: RGB-D frames (the Stage 1 format, docs/method.md §2.1) with per-patch geometry targets.

Each item is one frame after the shared preprocessing (docs/method.md §3)::

    {"image": [S, S, 3] uint8 RGB, "targets": [5, h, w] float32, "masks": [3, h, w] float32, "index": int}

targets from :func:`gaft.priors.targets.geometry_targets` with the ground plane the prior's RANSAC fits
(``prior``: a :class:`gaft.priors.variants.GeometricPrior`; its plane only, M* is not used). Images stay
uint8: normalisation and augmentation run in the module, seeded by the step, so that they are part of
what a resumed run repeats.

The corpus is read once, in ``setup`` (by ``num_workers`` loader processes), and held in memory: a
pretraining corpus is a few hundred frames, and an epoch then costs no decoding. A frame that cannot
be read, or has no valid depth, is left out and counted in the log. Splits and order are those of
Stage 1 (whole sequences held out with ``split_seed``; a seeded order per epoch cut into global
batches, resumable mid-epoch: :class:`gaft.data.forent_datamodule.GlobalBatchSampler`).
"""

from __future__ import annotations

import logging
from typing import Any

import lightning.pytorch as pl
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from gaft.data.forent_datamodule import GlobalBatchSampler, ResumableSampling, split_by_sequence
from gaft.data.preprocess import preprocess
from gaft.data.rgbd import MANIFEST, DatasetError, FrameError, TraversalSet
from gaft.priors.targets import geometry_targets
from gaft.priors.variants import GeometricPrior, Proximity, limit_blas_threads

log = logging.getLogger(__name__)


class _Frames(Dataset):
    """Frames of a traversal set, read, preprocessed and turned into targets (used once, by ``setup``)."""

    def __init__(self, traversal: TraversalSet, prior: GeometricPrior, size: int, crop: int, patch: int) -> None:
        self.traversal, self.prior, self.size, self.crop, self.patch = traversal, prior, size, crop, patch

    def __len__(self) -> int:
        return len(self.traversal)

    def __getitem__(self, index: int) -> dict[str, Any]:
        try:
            frame = self.traversal.frame(index)
        except FrameError as exc:
            return {"ok": False, "reason": exc.reason}
        pre = preprocess(frame.rgb, frame.depth, frame.camera, size=self.size, crop=self.crop)
        if not (pre.depth > 0).any():
            return {"ok": False, "reason": "no_valid_depth"}
        plane, failure, _ = self.prior.plane(pre.depth, pre.camera, self.traversal.frame_ids[index])
        t = geometry_targets(pre.depth, pre.camera, plane, self.patch)
        return {"ok": True, "reason": failure or "", "image": torch.from_numpy(np.ascontiguousarray(pre.rgb)),
                "targets": torch.from_numpy(t.values), "masks": torch.from_numpy(t.masks)}


def _collate(items: list[dict]) -> list[dict]:
    return items


def _worker_init(_: int) -> None:
    limit_blas_threads(1)
    torch.set_num_threads(1)


class _Memory(Dataset):
    def __init__(self, images: torch.Tensor, targets: torch.Tensor, masks: torch.Tensor) -> None:
        self.images, self.targets, self.masks = images, targets, masks

    def __len__(self) -> int:
        return len(self.images)

    def __getitem__(self, i: int) -> dict[str, Any]:
        return {"image": self.images[i], "targets": self.targets[i], "masks": self.masks[i], "index": i}


class PretrainDataModule(ResumableSampling, pl.LightningDataModule):
    """RGB-D traversal set → pretraining batches (see the module docstring).

    Args:
        root: traversal set folder (``manifest.csv`` + camera files), e.g. ``gaft synth --preset pretrain``'s.
        batch_size: frames per process and step.
        size, crop: preprocessing (docs/method.md §3); ``size`` must equal the backbone's image size.
        patch: the backbone's patch size (the target grid is ``size / patch``).
        prior: whose RANSAC ground plane gives the height target (its M* is not used).
        val_frac, split_seed: whole sequences held out for validation.
        shuffle_seed: seed of the training order.
        num_workers: processes that read the corpus once, in ``setup``.
    """

    def __init__(self, root: str, batch_size: int = 32, size: int = 112, crop: int = 448, patch: int = 14,
                 prior: GeometricPrior | None = None, val_frac: float = 0.1, split_seed: int = 0,
                 shuffle_seed: int = 0, num_workers: int = 0, manifest: str = MANIFEST) -> None:
        super().__init__()
        if batch_size < 1 or size % patch:
            raise ValueError(f"PretrainDataModule needs batch_size >= 1 and size a multiple of patch; got "
                             f"batch_size={batch_size}, size={size}, patch={patch}")
        self.root, self.batch_size, self.patch = root, int(batch_size), int(patch)
        self.size, self.crop = int(size), int(crop)
        self.prior = prior if prior is not None else Proximity()
        self.val_frac, self.split_seed, self.shuffle_seed = float(val_frac), int(split_seed), int(shuffle_seed)
        self.num_workers, self.manifest = int(num_workers), manifest
        self.traversal: TraversalSet | None = None
        self.train_set: _Memory | None = None
        self.val_set: _Memory | None = None
        self.skipped: dict[str, int] = {}
        self.no_plane = 0
        self._resume: dict[str, int] | None = None
        self._sampler: GlobalBatchSampler | None = None

    def record(self) -> dict[str, Any]:
        """What the data side of a pretraining is (compared on resume, written into the card)."""
        return {"root": str(self.root), "manifest_sha256": self._traversal().data_record()["manifest_sha256"],
                "size": self.size, "crop": self.crop, "patch": self.patch, "prior": self.prior.params(),
                "val_frac": self.val_frac, "split_seed": self.split_seed, "shuffle_seed": self.shuffle_seed,
                "batch_size": self.batch_size}

    def _traversal(self) -> TraversalSet:
        if self.traversal is None:
            self.traversal = TraversalSet(self.root, manifest=self.manifest)
        return self.traversal

    def setup(self, stage: str | None = None) -> None:
        if self.train_set is not None:
            return
        traversal = self._traversal()
        frames = _Frames(traversal, self.prior, self.size, self.crop, self.patch)
        loader = DataLoader(frames, batch_size=16, num_workers=self.num_workers, collate_fn=_collate,
                            worker_init_fn=_worker_init if self.num_workers else None)
        items = [item for batch in loader for item in batch]
        keep = [i for i, item in enumerate(items) if item["ok"]]
        for item in items:
            if not item["ok"]:
                self.skipped[item["reason"]] = self.skipped.get(item["reason"], 0) + 1
        self.no_plane = sum(1 for i in keep if items[i]["reason"])
        if not keep:
            raise DatasetError(f"{traversal.manifest_path}: no frame could be read with valid depth "
                               f"({', '.join(f'{k}: {v}' for k, v in self.skipped.items())})")
        sequences = [traversal.sequences[i] for i in keep]
        ids = [traversal.frame_ids[i] for i in keep]
        train, val = split_by_sequence(sequences, ids, self.val_frac, self.split_seed)
        stack = {k: torch.stack([items[keep[j]][k] for j in range(len(keep))]) for k in ("image", "targets", "masks")}
        self.train_set = _Memory(*(stack[k][train] for k in ("image", "targets", "masks")))
        self.val_set = _Memory(*(stack[k][val] for k in ("image", "targets", "masks")))
        log.info("pretraining corpus %s: %d frames (%d train, %d validation), %d without a ground plane "
                 "(no height target), skipped: %s", self.root, len(keep), len(train), len(val), self.no_plane,
                 self.skipped or "none")

    def _world(self) -> tuple[int, int]:
        trainer = self.trainer
        return (trainer.world_size, trainer.global_rank) if trainer is not None else (1, 0)

    def train_dataloader(self) -> DataLoader:
        self.setup("fit")
        world, rank = self._world()
        sampler = GlobalBatchSampler(len(self.train_set), self.batch_size, world, rank, self.shuffle_seed)
        if sampler.num_batches == 0:
            raise DatasetError(f"the training split of {self.root} has {len(self.train_set)} frames, fewer than one "
                               f"batch of {self.batch_size} × {world} processes")
        return DataLoader(self.train_set, batch_size=self.batch_size, sampler=self._sampled(sampler))

    def val_dataloader(self) -> DataLoader | list:
        self.setup("validate")
        return DataLoader(self.val_set, batch_size=self.batch_size) if len(self.val_set) else []

    def preview_batch(self, count: int) -> dict[str, Any] | None:
        """The first ``count`` validation frames (training frames when there is no split), for the image grid."""
        self.setup("fit")
        dataset = self.val_set if len(self.val_set) else self.train_set
        n = min(count, len(dataset))
        if n < 1:
            return None
        return {"image": dataset.images[:n], "targets": dataset.targets[:n], "masks": dataset.masks[:n]}


__all__ = ["PretrainDataModule"]

