"""Stage 1 data: RGB-D traversal frames with their geometric prior, as a LightningDataModule.

Each item is one frame after the shared preprocessing (docs/method.md §3) with its prior (docs/method.md §4)::

    {"image": [3, S, S] float32 normalised RGB, "prior": [S, S] M*, "valid": [S, S] W_valid,
     "ok": bool, "has_image": bool, "frame_id": str, "reason": str, "detail": str}

``detail`` is why a frame was left out in words (its file, its manifest line, what was expected), "" when
it was not: a fit that leaves every frame out names the first one of each reason.

The prior is computed in the loader workers (``prior_cache: null``) or read from the output folder of
``gaft prior`` (``prior_cache: DIR``); a folder whose ``prior.json`` records other prior parameters
or other preprocessing, another manifest or camera file (by sha256), or frames whose depth file has
changed since, is refused, and so is a folder that ``gaft prior`` is still writing. A frame whose
prior failed, or whose files cannot be read, stays in its batch with ``ok = False`` and W_valid ≡ 0:
the Stage 1 module leaves it out of L_geo (and out of L_KL when its files could not be read,
``has_image = False``) and counts it (by ``reason``) in the log, so a bad frame never stops an epoch.

Splits: whole sequences go to validation (``val_frac`` of them, drawn with ``split_seed``); frames
without a sequence are each their own group. Training order: a permutation per epoch drawn from
(``shuffle_seed``, epoch), cut into *global* batches of ``batch_size × world size``; rank r takes
slice r of each, so DDP on n processes sees the batches one process sees with ``n × batch_size``.
The last incomplete global batch of an epoch is dropped (which frames that is changes every epoch).
The position inside the epoch is part of Lightning checkpoints, so a run resumed from a mid-epoch
``last.ckpt`` sees exactly the batches an uninterrupted run sees.
"""

from __future__ import annotations

import logging
import os
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, DistributedSampler, default_collate

from gaft.data.failures import UNEXPECTED
from gaft.data.frame_prior import compute_frame_prior, input_change
from gaft.data.preprocess import normalize_rgb, preprocess
from gaft.data.rgbd import MANIFEST, DatasetError, FrameError, TraversalSet
from gaft.priors.cache import (
    PRIOR_JSON,
    PriorLock,
    PriorLockedError,
    PriorRecordError,
    cache_record,
    prior_file,
    read_frame_entry,
    read_index,
    read_prior,
    record_mismatch,
)
from gaft.priors.variants import GeometricPrior, limit_blas_threads

log = logging.getLogger(__name__)

NOT_IN_CACHE = "not_in_cache"
PRIOR_FAILED = "prior_failed"  # a cached frame whose W_valid is all zero (the cache keeps no reason per frame)


def split_by_sequence(sequences: Sequence[str], frame_ids: Sequence[str], val_frac: float,
                      seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Frame indices ``(train, val)``: ``round(val_frac × groups)`` whole groups (at least one) go to val.

    A group is a sequence; a frame with an empty sequence is a group of its own. ``val_frac = 0``
    puts everything in training. The draw depends only on the sorted group names and ``seed``.
    """
    if not 0.0 <= val_frac < 1.0:
        raise ValueError(f"val_frac must be in [0, 1), got {val_frac}")
    groups = np.array([s if s else f"\0frame:{f}" for s, f in zip(sequences, frame_ids)])
    names = np.unique(groups)  # sorted
    everything = np.arange(len(groups))
    if val_frac == 0.0:
        return everything, everything[:0]
    if len(names) < 2:
        raise DatasetError(f"val_frac={val_frac} needs at least 2 sequences to hold whole sequences out, the set has "
                           f"{len(names)}; add a 'sequence' column to the manifest or set val_frac: 0")
    n_val = min(len(names) - 1, max(1, round(val_frac * len(names))))
    held_out = np.random.default_rng(seed).choice(names, size=n_val, replace=False)
    is_val = np.isin(groups, held_out)
    return everything[~is_val], everything[is_val]


class GlobalBatchSampler(DistributedSampler):
    """Seeded per-epoch order, cut into global batches; this rank's slice of each; resumable mid-epoch.

    A ``DistributedSampler`` subclass only so that Lightning keeps it under DDP instead of wrapping
    it in another distributed sampler; it shards by itself.
    """

    def __init__(self, size: int, batch_size: int, num_replicas: int = 1, rank: int = 0, seed: int = 0) -> None:
        super().__init__(range(size), num_replicas=num_replicas, rank=rank, shuffle=True, seed=seed, drop_last=True)
        self.size, self.batch_size = size, batch_size
        self.num_batches = size // (batch_size * num_replicas)
        self._skip: tuple[int, int] | None = None  # (epoch, batches already consumed in it)

    def resume(self, epoch: int, batches_done: int) -> None:
        """Start at epoch ``epoch`` after ``batches_done`` of its batches (applied to one iteration)."""
        self.set_epoch(epoch)
        self._skip = (epoch, batches_done)

    def order(self, epoch: int) -> np.ndarray:
        """This rank's indices for ``epoch``: ``[num_batches × batch_size]``, batch after batch."""
        perm = np.random.default_rng([self.seed, epoch]).permutation(self.size)
        used = self.num_batches * self.batch_size * self.num_replicas
        return perm[:used].reshape(self.num_batches, self.num_replicas, self.batch_size)[:, self.rank].reshape(-1)

    def __iter__(self) -> Iterator[int]:
        order = self.order(self.epoch)
        if self._skip is not None and self._skip[0] == self.epoch:
            order = order[self._skip[1] * self.batch_size :]
        self._skip = None
        return iter(order.tolist())

    def __len__(self) -> int:
        return self.num_batches * self.batch_size


class TraversalDataset(Dataset):
    """Frames ``indices`` of a :class:`TraversalSet` with their prior (computed, or read from a cache)."""

    def __init__(self, traversal: TraversalSet, indices: Sequence[int], prior: GeometricPrior,
                 prior_cache: str | os.PathLike | None = None, size: int = 224, crop: int = 448) -> None:
        self.traversal = traversal
        self.indices = [int(i) for i in indices]
        self.prior = prior
        self.prior_cache = None if prior_cache is None else Path(prior_cache)
        self.size, self.crop = size, crop

    def __len__(self) -> int:
        return len(self.indices)

    def frame_id(self, item: int) -> str:
        return self.traversal.frame_ids[self.indices[item]]

    def _empty(self, frame_id: str, reason: str, detail: str) -> dict[str, Any]:
        s = self.size
        return {"image": torch.zeros(3, s, s), "prior": torch.zeros(s, s), "valid": torch.zeros(s, s),
                "ok": False, "has_image": False, "frame_id": frame_id, "reason": reason, "detail": detail}

    def __getitem__(self, item: int) -> dict[str, Any]:
        index = self.indices[item]
        frame_id = self.traversal.frame_ids[index]
        try:
            if self.prior_cache is None:
                pre, result = compute_frame_prior(self.traversal, index, self.prior, self.size, self.crop)
                prior, valid, reason = result.prior, result.valid, result.failure or ""
            else:
                frame = self.traversal.frame(index)
                pre = preprocess(frame.rgb, None, None, size=self.size, crop=self.crop)
                if not prior_file(self.prior_cache, frame_id).is_file():
                    return self._empty(frame_id, NOT_IN_CACHE, f"{self.traversal.location(index)}: frame "
                                                               f"{frame_id} has no prior in {self.prior_cache}")
                prior, valid = read_prior(self.prior_cache, frame_id, self.size)
                reason = "" if valid.any() else PRIOR_FAILED
        except FrameError as exc:
            return self._empty(frame_id, exc.reason, str(exc))
        except Exception as exc:  # a frame no reader anticipated is counted, not fatal (docs/method.md §4)
            message = f"{self.traversal.location(index)}: {type(exc).__name__}: {exc}"
            warnings.warn(message, stacklevel=1)
            return self._empty(frame_id, UNEXPECTED, message)
        ok = not reason
        return {
            "image": torch.from_numpy(normalize_rgb(pre.rgb)),
            "prior": torch.from_numpy(np.ascontiguousarray(prior, dtype=np.float32)),
            "valid": torch.from_numpy(np.ascontiguousarray(valid, dtype=np.float32) if ok
                                      else np.zeros_like(valid, dtype=np.float32)),
            "ok": ok,
            "has_image": True,
            "frame_id": frame_id,
            "reason": reason,
            "detail": f"{self.traversal.location(index)} (frame {frame_id}): {reason}" if reason else "",
        }


def _worker_init(_: int) -> None:
    limit_blas_threads(1)  # the prior's small matrix products; many workers would oversubscribe the cores
    torch.set_num_threads(1)


class ResumableSampling:
    """The DataModule half of an exact mid-epoch resume over a :class:`GlobalBatchSampler`.

    ``state_dict`` saves the sampler's epoch and the batches consumed in it; ``load_state_dict`` keeps them
    until :meth:`_sampled` hands them to the next training sampler. Used by the Stage 1 and the pretraining
    DataModules.
    """

    trainer: Any
    _resume: dict[str, int] | None = None
    _sampler: GlobalBatchSampler | None = None

    def _sampled(self, sampler: GlobalBatchSampler) -> GlobalBatchSampler:
        """``sampler``, moved to a restored position if there is one; remembered for :meth:`state_dict`."""
        if self._resume is not None:
            sampler.resume(self._resume["epoch"], self._resume["batches_done"])
            self._resume = None
        self._sampler = sampler
        return sampler

    def state_dict(self) -> dict[str, Any]:
        trainer = self.trainer
        if trainer is None or self._sampler is None:
            return {}
        # The epoch the consumed batches belong to is the sampler's (Lightning set it when that epoch began):
        # at an epoch's end ``trainer.current_epoch`` already names the next one, whose batches are not
        # consumed, and a resume must not skip them.
        return {"epoch": int(self._sampler.epoch),
                "batches_done": int(trainer.fit_loop.epoch_loop.batch_progress.current.processed)}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        if state_dict:
            self._resume = {"epoch": int(state_dict["epoch"]), "batches_done": int(state_dict["batches_done"])}


class ForEntDataModule(ResumableSampling, pl.LightningDataModule):
    """RGB-D traversal set → Stage 1 batches (see the module docstring for splits, order and failures).

    Args:
        root: traversal set folder (holds ``manifest.csv`` and the camera files).
        prior: the geometric prior (a registered variant, e.g. ``gaft.priors.Proximity``).
        batch_size: frames per process and step (the global batch is this × number of processes).
        val_frac: fraction of sequences held out for validation.
        split_seed: seed of the held-out sequences (kept apart from the training seed, so every run of
            a study validates on the same frames).
        prior_cache: output folder of ``gaft prior`` to read M* from; ``None`` computes it in the workers.
        shuffle_seed: seed of the training order; ``None`` takes ``--seed_everything`` (0 without it).
        num_workers: loader processes.
        size, crop: preprocessing (docs/method.md §3); ``size`` must equal the backbone's image size.
        manifest: manifest file name inside ``root``.
        pin_memory: pin host memory (for GPU runs).
        allow_outside_root: accept manifest paths that leave ``root`` (absolute, ``..``, a symlink out),
            for a shared image store.
    """

    def __init__(self, root: str, prior: GeometricPrior, batch_size: int, val_frac: float, split_seed: int,
                 prior_cache: str | None = None, shuffle_seed: int | None = None, num_workers: int = 0,
                 size: int = 224, crop: int = 448, manifest: str = MANIFEST, pin_memory: bool = False,
                 allow_outside_root: bool = False) -> None:
        super().__init__()
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if not 0.0 <= val_frac < 1.0:  # refused here, before the manifest is read (split_by_sequence checks too)
            raise ValueError(f"val_frac must be in [0, 1), got {val_frac}")
        self.root, self.prior, self.prior_cache = root, prior, prior_cache
        self.batch_size, self.val_frac, self.split_seed = int(batch_size), float(val_frac), int(split_seed)
        self.shuffle_seed, self.num_workers = shuffle_seed, int(num_workers)
        self.size, self.crop, self.manifest, self.pin_memory = int(size), int(crop), manifest, pin_memory
        self.allow_outside_root = bool(allow_outside_root)
        self.traversal: TraversalSet | None = None
        self.train_set: TraversalDataset | None = None
        self.val_set: TraversalDataset | None = None
        self._resume: dict[str, int] | None = None
        self._sampler: GlobalBatchSampler | None = None
        self.save_hyperparameters({
            "root": str(root), "prior": prior.params(), "prior_cache": prior_cache, "batch_size": self.batch_size,
            "val_frac": self.val_frac, "split_seed": self.split_seed, "shuffle_seed": shuffle_seed,
            "size": self.size, "crop": self.crop,
        })

    # setup ------------------------------------------------------------------------------------
    def check_cache(self, traversal: TraversalSet) -> None:
        """Refuse a ``gaft prior`` folder that does not hold this config's priors of ``traversal``.

        Refused: a folder made with other prior parameters or preprocessing, by an older gaft, from
        another manifest or camera file, one whose frames were computed from depth files that have
        changed since (size, or sha256 when only the mtime moved), and one ``gaft prior`` is writing.
        """
        cache = Path(self.prior_cache)
        if not cache.is_dir():
            raise DatasetError(f"prior_cache {cache} is not a folder (make one with 'gaft prior --data {self.root} "
                               f"--out {cache}')")
        try:
            with PriorLock(cache, shared=True):
                self._check_cache(cache, traversal)
        except PriorLockedError:
            raise DatasetError(f"prior_cache {cache} is being written by 'gaft prior' ({PriorLock(cache).holder()}, "
                               f"{cache / 'prior.lock'}); train once it has finished") from None

    def _check_cache(self, cache: Path, traversal: TraversalSet) -> None:
        try:  # the folder's parameters: one check, shared with gaft prior (gaft.priors.cache.record_mismatch)
            saved, why = record_mismatch(cache, cache_record(self.prior.params(), self.size, self.crop),
                                         "in the cache", "in the config")
        except PriorRecordError as exc:
            raise DatasetError(f"prior_cache: {exc}") from exc
        if saved is None:
            raise DatasetError(f"prior_cache {cache} has no prior.json: not an output folder of 'gaft prior'")
        if why:
            raise DatasetError(f"prior_cache {why}; refusing to train on a stale prior. Point prior_cache at a "
                               "matching folder, rerun 'gaft prior' with these parameters, or set prior_cache: null "
                               "to compute it on the fly.")
        self._check_data(cache, saved.get("data") or {}, traversal)

    def _check_data(self, cache: Path, recorded: dict, traversal: TraversalSet) -> None:
        """The folder was made from this manifest and these camera files, and no cached frame's depth changed."""
        current = traversal.data_record()
        if recorded.get("manifest_sha256") != current["manifest_sha256"]:
            made_from = recorded.get("manifest_path") or recorded.get("manifest") or "an unrecorded manifest"
            raise DatasetError(
                f"prior_cache {cache / PRIOR_JSON} was made from another data set: from {made_from} (sha256 "
                f"{str(recorded.get('manifest_sha256'))[:12]}), while data.root's manifest is "
                f"{traversal.manifest_path} (sha256 {current['manifest_sha256'][:12]}). Point prior_cache at the "
                f"priors of this set, or run 'gaft prior --data {self.root} --out {cache}'.")
        cameras = current["cameras"]
        if (recorded.get("cameras") or {}) != cameras:
            names = sorted(k for k in set(cameras) | set(recorded.get("cameras") or {})
                           if cameras.get(k) != (recorded.get("cameras") or {}).get(k))
            raise DatasetError(f"prior_cache {cache / PRIOR_JSON} was made with other camera files ({', '.join(names)} "
                               f"differ from those of {self.root}); rerun 'gaft prior --data {self.root} --out "
                               f"{cache} --overwrite true'")
        index = read_index(cache)
        changed = []
        for i, frame_id in enumerate(traversal.frame_ids):
            if not prior_file(cache, frame_id).is_file():
                continue
            entry = index.get(frame_id) or read_frame_entry(cache, frame_id)
            change = "it records no input fingerprint" if not (entry and entry.get("inputs")) else \
                input_change(entry["inputs"], traversal, i, cameras)[0]
            if change:
                changed.append(f"{traversal.location(i)}: frame {frame_id}: {change}")
        if changed:
            shown = "\n  ".join(changed[:10]) + (f"\n  ... and {len(changed) - 10} more" if len(changed) > 10 else "")
            raise DatasetError(f"prior_cache {cache}: {len(changed)} frame(s) were computed from files that have "
                               f"changed since:\n  {shown}\nRecompute them: 'gaft prior --data {self.root} --out "
                               f"{cache} --overwrite true'")

    def setup(self, stage: str | None = None) -> None:
        if self.traversal is not None:
            return
        traversal = TraversalSet(self.root, manifest=self.manifest, allow_outside_root=self.allow_outside_root)
        if self.prior_cache is not None:
            self.check_cache(traversal)
        train, val = split_by_sequence(traversal.sequences, traversal.frame_ids, self.val_frac, self.split_seed)
        if self.prior_cache is not None:
            missing = sum(not prior_file(self.prior_cache, f).is_file() for f in traversal.frame_ids)
            if missing == len(traversal):
                raise DatasetError(f"prior_cache {self.prior_cache} holds no frame of {traversal.manifest_path}; "
                                   "run 'gaft prior' first")
            if missing:
                log.warning("%d of %d frames have no prior in %s (unreadable when 'gaft prior' ran?); they are "
                            "excluded from the loss and counted as %r", missing, len(traversal), self.prior_cache,
                            NOT_IN_CACHE)
        self.train_set = TraversalDataset(traversal, train, self.prior, self.prior_cache, self.size, self.crop)
        self.val_set = TraversalDataset(traversal, val, self.prior, self.prior_cache, self.size, self.crop)
        self.traversal = traversal
        n_seq = len({s for s in traversal.sequences if s})
        log.info("traversal set %s: %d frames (%d sequences); %d train, %d validation frames; prior %s (%s)",
                 self.root, len(traversal), n_seq, len(train), len(val), self.prior.name,
                 f"from {self.prior_cache}" if self.prior_cache else "computed in the loader workers")

    # loaders ----------------------------------------------------------------------------------
    def _world(self) -> tuple[int, int]:
        trainer = self.trainer
        return (trainer.world_size, trainer.global_rank) if trainer is not None else (1, 0)

    def _seed(self) -> int:
        if self.shuffle_seed is not None:
            return int(self.shuffle_seed)
        return int(os.environ.get("PL_GLOBAL_SEED", 0))

    def _loader(self, dataset: Dataset, **kwargs: Any) -> DataLoader:
        pin = self.pin_memory and torch.cuda.is_available()
        return DataLoader(dataset, batch_size=self.batch_size, num_workers=self.num_workers, pin_memory=pin,
                          worker_init_fn=_worker_init if self.num_workers else None, collate_fn=default_collate,
                          **kwargs)

    def train_dataloader(self) -> DataLoader:
        self.setup("fit")
        world, rank = self._world()
        sampler = GlobalBatchSampler(len(self.train_set), self.batch_size, world, rank, self._seed())
        if sampler.num_batches == 0:
            raise DatasetError(f"the training split of {self.root} has {len(self.train_set)} frames, fewer than one "
                               f"global batch ({self.batch_size} × {world} processes)")
        return self._loader(self.train_set, sampler=self._sampled(sampler))

    def val_dataloader(self) -> DataLoader | list:
        self.setup("validate")
        return self._loader(self.val_set, shuffle=False) if len(self.val_set) else []

    def preview_batch(self, count: int) -> dict[str, Any] | None:
        """A fixed batch of the first ``count`` validation frames (training frames when there is no split)."""
        self.setup("fit")
        dataset = self.val_set if len(self.val_set) else self.train_set
        if count < 1 or not len(dataset):
            return None
        return default_collate([dataset[i] for i in range(min(count, len(dataset)))])



__all__ = ["ForEntDataModule", "GlobalBatchSampler", "TraversalDataset", "split_by_sequence"]
