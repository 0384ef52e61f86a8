"""Supervised PEFT baselines (docs/method.md §10), trained inside the repeated-LOSO protocol, one model per split.

:class:`SupervisedBaseline` runs the whole baseline for one seed (``gaft supervised --config
configs/baselines/<name>.yaml``). For each (repetition, direction) of the repeated-LOSO protocol it

1. takes that direction's outer training set (originals and variants) from
   :class:`gaft.evaluation.splits.LosoSplitter`, the same splits as every method;
2. builds the backbone and a fresh adapter seeded from (seed, repetition, direction) and trains
   :class:`gaft.modules.supervised.SupervisedAdaptation` on it with a Lightning ``Trainer``;
3. saves the adapter (:func:`gaft.adapters.io.save_adapter`), freezes it and extracts features of every
   frame with :meth:`gaft.pipelines.hazard.Stage2Runner.extract` (so the feature cache applies);
4. evaluates that one direction with :func:`gaft.evaluation.protocol.run_protocol` on its own features
   (``features_for``): a new probe, the inner-CV threshold, the same result files as GAFT.

The head trained in step 2 is discarded: the baseline is judged, like GAFT, by a probe on frozen features.
A rerun skips pairs already in ``results.csv`` and reuses a saved adapter trained with the same settings.
``retrain_every_repetition: false`` trains once per direction, on repetition 0, and reuses that adapter
for every repetition; the test normals of later repetitions were then seen in training, which the
summary's notes and the log say.

Output (``out_dir``, default ``runs/baselines/{method}/run{run}``): ``protocol.json``, ``results.csv``,
``summary.json``, ``tensorboard/`` of the protocol, and ``models/rep{R:03d}_dir{D}/`` per trained pair
(``adapter.safetensors`` + ``adapter.json``, ``features_<pooling>.npz``, the training's TensorBoard log).
"""

from __future__ import annotations

import inspect
import json
import logging
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import numpy as np
import torch
from lightning.pytorch.utilities import rank_zero_info
from torch.utils.data import DataLoader

from gaft.adapters.base import Adapter
from gaft.adapters.io import read_adapter_record
from gaft.backbone import BackboneConfig
from gaft.data.hazard_datamodule import HazardDataModule, HazardDataset, LabelledRows
from gaft.evaluation.features import FeatureTable
from gaft.evaluation.protocol import ProtocolConfig, run_protocol
from gaft.evaluation.splits import LosoSplitter, Split
from gaft.heads.pooling import POOLING_MODES
from gaft.modules.extractor import HazardFeatureExtractor
from gaft.modules.precision import effective_precision
from gaft.modules.supervised import SupervisedAdaptation, SupervisedTraining
from gaft.pipelines.hazard import Stage2Runner, Stage2Settings

log = logging.getLogger(__name__)

LEAKAGE_CAVEAT = (
    "retrain_every_repetition: false: each direction's adapter was trained once, on repetition 0's outer "
    "training set, and reused for every repetition; test normals of later repetitions were seen in training, "
    "so their LOSO scores are optimistic (docs/method.md §10)"
)
# Trainer arguments the runner sets itself, per (repetition, direction)
RESERVED_TRAINER_KEYS = ("logger", "callbacks", "default_root_dir", "enable_checkpointing")
# Trainer arguments that do not change what is trained, so a resumed run may change them
COSMETIC_TRAINER_KEYS = ("accelerator", "enable_progress_bar", "enable_model_summary", "log_every_n_steps")



def pair_seed(seed: int, repetition: int, direction: int) -> int:
    """Seed of the adapter init and data order of one (seed, repetition, direction), from a SeedSequence."""
    return int(np.random.SeedSequence([int(seed), int(repetition), int(direction)]).generate_state(1)[0])


def _with_precision(trainer: dict[str, Any], announce: bool = True) -> dict[str, Any]:
    precision = effective_precision(trainer.get("precision"), trainer.get("accelerator", "auto"), announce)
    return {**trainer, "precision": precision} if "precision" in trainer else trainer


class SupervisedBaseline:
    """One seed of a supervised PEFT baseline through the repeated-LOSO protocol (see the module docstring).

    Args:
        method: method name in the outputs (``sup_lora_qkv``, ``sup_lora_qkv_mlp``, ``vpt_deep``, ``adaptformer``).
        backbone: the ViT (``--backbone.weights FILE`` for DINOv2's weights).
        adapter: the adapter to train (a template: every pair gets a fresh one with these arguments).
        data: the hazard set (originals and variants); its ``batch_size`` and ``num_workers`` serve training
            and extraction.
        training: optimiser, loss and head settings of :class:`SupervisedAdaptation`.
        trainer: Lightning ``Trainer`` arguments of each pair's training (``max_epochs``, ``precision``, ...);
            the runner sets ``logger``, ``callbacks``, ``default_root_dir`` and ``enable_checkpointing``.
        protocol: the Stage 2 protocol (its ``seed`` fixes the splits, shared with every method).
        pooling: pooling of the features the protocol evaluates.
        retrain_every_repetition: train per (repetition, direction); ``false`` trains once per direction on
            repetition 0 (cheaper, and leaky: see the module docstring).
        seed: run index: seeds adapter init and data order, names the run for pairing.
        out_dir: output folder; may use ``{method}`` and ``{run}`` (the seed).
        cache_dir: feature cache folder (:mod:`gaft.evaluation.cache`); may use ``{out_dir}`` (default
            ``OUT/cache``, inside the output folder); ``None`` extracts every time.
        tensorboard: write each pair's training curve under its ``models/`` folder.
    """

    def __init__(
        self,
        method: str,
        backbone: BackboneConfig,
        adapter: Adapter,
        data: HazardDataModule,
        training: SupervisedTraining | None = None,
        trainer: dict[str, Any] | None = None,
        protocol: ProtocolConfig | None = None,
        pooling: str = "rollout",
        retrain_every_repetition: bool = True,
        seed: int = 0,
        out_dir: str = "runs/baselines/{method}/run{run}",
        cache_dir: str | None = "{out_dir}/cache",
        tensorboard: bool = True,
    ) -> None:
        if not method or not isinstance(method, str):
            raise ValueError(f"method must be a non-empty name, got {method!r}")
        if not isinstance(adapter, Adapter):
            raise TypeError(f"adapter must be a gaft.adapters.base.Adapter (class_path + init_args), "
                            f"got {type(adapter).__name__}")
        if not isinstance(data, HazardDataModule):
            raise TypeError(f"data must be a gaft.data.hazard_datamodule.HazardDataModule, got {type(data).__name__}")
        if pooling not in POOLING_MODES:
            raise ValueError(f"pooling must be one of {', '.join(POOLING_MODES)}, got {pooling!r}")
        if data.size != backbone.img_size:
            raise ValueError(f"data.size {data.size} differs from backbone.img_size {backbone.img_size}; "
                             "set both to the same value")
        if isinstance(seed, bool) or int(seed) != seed or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        self.method, self.backbone, self.data = method, backbone, data
        self.adapter_spec = adapter.config()  # the template is never injected
        self.training = training or SupervisedTraining()
        self.trainer_args = self._check_trainer(dict(trainer or {}))
        self.protocol = ProtocolConfig.coerce(protocol)
        self.pooling = pooling
        self.retrain_every_repetition = bool(retrain_every_repetition)
        self.seed = int(seed)
        self.out_dir = Path(out_dir.format(method=method, run=self.seed))
        self.cache_dir = None if cache_dir is None else cache_dir.format(out_dir=self.out_dir)
        self.tensorboard = bool(tensorboard)
        self.adapter_params = self._count_adapter_parameters()
        self.trained_pairs: list[tuple[int, int]] = []  # (repetition, direction) trained by this object

    # settings -------------------------------------------------------------------------------------
    @staticmethod
    def _check_trainer(args: dict[str, Any]) -> dict[str, Any]:
        known = set(inspect.signature(pl.Trainer.__init__).parameters) - {"self"}
        unknown = sorted(set(args) - known)
        if unknown:
            raise ValueError(f"trainer: unknown Lightning Trainer argument(s) {unknown}")
        reserved = sorted(set(args) & set(RESERVED_TRAINER_KEYS))
        if reserved:
            raise ValueError(f"trainer: {reserved} are set by the supervised runner for each (repetition, "
                             "direction); remove them (use tensorboard: false to turn the logs off)")
        if args.get("devices", 1) not in (1, "1"):
            raise ValueError(f"trainer.devices must be 1, got {args['devices']!r}: the runner trains one model per "
                             "(repetition, direction) in one process; run several seeds in parallel instead")
        return {"devices": 1, **args}

    def _count_adapter_parameters(self) -> int:
        from gaft.adapters import ADAPTERS

        shapes = replace(self.backbone, weights=None).build(device="meta")  # no values, no weights file read
        return int(ADAPTERS.build(self.adapter_spec).inject(shapes).num_parameters())

    @property
    def weights_sha256(self) -> str:
        return self.backbone.weights_hash()

    def settings(self) -> dict[str, Any]:
        """What the trained adapters depend on; a resumed run must match (recorded in ``protocol.json``)."""
        data = self.data
        return json.loads(json.dumps({
            "backbone": {**self.backbone.fields(), "weights": None, "weights_sha256": self.weights_sha256},
            "adapter": self.adapter_spec,
            "training": asdict(self.training),
            "trainer": {k: v for k, v in _with_precision(self.trainer_args, announce=False).items()
                        if k not in COSMETIC_TRAINER_KEYS},
            "batch_size": int(data.batch_size),
            "data": {"variants": int(data.variants), "augment_seed": int(data.augment_seed), "size": int(data.size),
                     "crop": int(data.crop)},
            "pooling": self.pooling,
            "retrain_every_repetition": self.retrain_every_repetition,
            "seed": self.seed,
        }, default=str))

    def pair_dir(self, repetition: int, direction: int) -> Path:
        return self.out_dir / "models" / f"rep{repetition:03d}_dir{direction}"

    # one pair -------------------------------------------------------------------------------------
    def train_pair(self, split: Split, settings: dict[str, Any]) -> Path:
        """Train (or reuse) the adapter of one split; returns its ``adapter.safetensors``."""
        from gaft.adapters import ADAPTERS

        folder = self.pair_dir(split.repetition, split.direction)
        path = folder / "adapter.safetensors"
        if path.is_file():
            saved = read_adapter_record(path).get("training", {})
            if saved.get("settings") == settings and saved.get("split_id") == split.split_id:
                rank_zero_info(f"{path}: trained adapter found, reused")
                return path
            raise ValueError(f"{path} was trained with other settings or on another split (split "
                             f"{saved.get('split_id')!r}, expected {split.split_id!r}); use another out_dir or delete "
                             f"{folder}")
        s = pair_seed(self.seed, split.repetition, split.direction)
        pl.seed_everything(s, workers=True, verbose=False)
        module = SupervisedAdaptation(self.backbone, ADAPTERS.build(self.adapter_spec), **asdict(self.training))
        self.data.setup("test")
        dataset = self.data.dataset
        rows = LabelledRows(HazardDataset(dataset.manifest, dataset.rows, dataset.augment_seed,
                                          dataset.augment_config, dataset.size, dataset.crop), split.train)
        loader = DataLoader(rows, batch_size=self.data.batch_size, shuffle=True, num_workers=self.data.num_workers,
                            generator=torch.Generator().manual_seed(s), pin_memory=torch.cuda.is_available())
        logger: Any = False
        if self.tensorboard:
            from lightning.pytorch.loggers import TensorBoardLogger

            logger = TensorBoardLogger(save_dir=str(folder), name="tensorboard", version="", default_hp_metric=False)
        trainer = pl.Trainer(**_with_precision(self.trainer_args), logger=logger, enable_checkpointing=False,
                             default_root_dir=str(folder))
        trainer.fit(module, train_dataloaders=loader)
        loss = trainer.callback_metrics.get("train/loss_epoch")
        module.export_adapter(
            path, weights_sha256=self.weights_sha256, settings=settings, seed=self.seed,
            repetition=split.repetition, direction=split.direction, heldout=split.heldout, split_id=split.split_id,
            pair_seed=s, train_rows=len(split.train), final_train_loss=None if loss is None else float(loss),
        )
        self.trained_pairs.append((split.repetition, split.direction))
        return path

    def extract_pair(self, adapter_file: Path) -> FeatureTable:
        """Features of every hazard row with the adapted, frozen backbone (cached when ``cache_dir`` is set)."""
        folder = adapter_file.parent
        extractor = HazardFeatureExtractor(backbone=self.backbone, adapter=str(adapter_file), pooling=[self.pooling])
        settings = Stage2Settings(method=self.method, protocol=self.protocol, run=self.seed, out_dir=str(folder),
                                  cache_dir=self.cache_dir)
        accelerator = self.trainer_args.get("accelerator", "auto")
        trainer = pl.Trainer(accelerator=accelerator, devices=1, precision="32-true", logger=False,
                             enable_checkpointing=False, default_root_dir=str(folder),
                             enable_progress_bar=self.trainer_args.get("enable_progress_bar", True),
                             enable_model_summary=False)
        return Stage2Runner(extractor, trainer, settings).extract(self.data, loop="predict").tables[self.pooling]

    # the run --------------------------------------------------------------------------------------
    def frames(self) -> FeatureTable:
        """The hazard set's rows (no features): what the protocol splits."""
        self.data.setup("test")
        rows = self.data.rows
        notes = [] if self.retrain_every_repetition else [LEAKAGE_CAVEAT]
        return FeatureTable(
            features=np.zeros((len(rows), 0), dtype=np.float32), label=rows.label, scenario=rows.scenario,
            source=rows.source, is_augmented=rows.is_augmented, frame_id=rows.frame_id, sequence=rows.sequence,
            meta={"method": self.method, "run": self.seed, "adapter_params": self.adapter_params,
                  "pooling": self.pooling, "notes": notes},
            origin=f"hazard set {self.data.root}",
        )

    def run(self) -> dict[str, Any]:
        """Train, extract and evaluate every missing (repetition, direction); returns the summary."""
        frames = self.frames()
        cfg = self.protocol
        splitter = LosoSplitter(frames, seed=cfg.seed, folds=cfg.folds, normal_split_by=cfg.normal_split_by)
        settings = self.settings()
        if not self.retrain_every_repetition:
            log.warning("%s (%s, seed %d)", LEAKAGE_CAVEAT, self.method, self.seed)
        total = cfg.repetitions * splitter.k
        memo: dict[tuple[int, int], FeatureTable] = {}

        def features_for(repetition: int, direction: int) -> FeatureTable:
            trained_on = repetition if self.retrain_every_repetition else 0
            key = (trained_on, direction)
            if key not in memo:
                step = repetition * splitter.k + direction + 1
                rank_zero_info(f"{self.method} seed {self.seed}: [{step}/{total}] repetition {repetition}, held-out "
                               f"{splitter.scenarios[direction]!r}" + ("" if trained_on == repetition else
                                                                       " (adapter of repetition 0)"))
                adapter_file = self.train_pair(splitter.split(trained_on, direction), settings)
                if self.retrain_every_repetition:
                    memo.clear()  # each table serves one pair
                memo[key] = self.extract_pair(adapter_file)
            return memo[key]

        meta = {
            "method": self.method,
            "run": self.seed,
            "adapter_params": self.adapter_params,
            "retrain_every_repetition": self.retrain_every_repetition,
            "adapter": self.adapter_spec,
            "training": asdict(self.training),
            "backbone": {"name": self.backbone.name, "weights_sha256": self.weights_sha256},
            "models_dir": "models",
        }
        return run_protocol(frames, self.out_dir, replace(cfg, progress=False), meta, features_for=features_for,
                            method_settings=settings)


# configuration: the parser of gaft supervised ----------------------------------------------------


def add_arguments(parser) -> None:
    """The baseline's config keys (top level: :class:`SupervisedBaseline`'s arguments) on a jsonargparse parser."""
    parser.add_class_arguments(SupervisedBaseline, fail_untyped=True, sub_configs=True)


def build_parser(prog: str = "gaft supervised", description: str | None = None):
    """A jsonargparse parser of a baseline's config, with ``--config`` (several files merge in order)."""
    from jsonargparse import ActionConfigFile, ArgumentParser

    parser = ArgumentParser(prog=prog, description=description, default_meta=False)
    parser.add_argument("--config", action=ActionConfigFile, help="config file(s) (YAML), merged in order")
    add_arguments(parser)
    return parser


def from_config(cfg) -> SupervisedBaseline:
    """The baseline of a parsed config whose classes are instantiated (the ``config`` key is ignored)."""
    objects = cfg.as_dict() if hasattr(cfg, "as_dict") else dict(cfg)
    objects.pop("config", None)
    return SupervisedBaseline(**objects)


def instantiate(argv: list[str], parser=None) -> SupervisedBaseline:
    """Parse ``argv`` (``--config FILE``..., dotted overrides) with ``parser`` (default :func:`build_parser`)
    and build the baseline it describes, without running it."""
    parser = parser or build_parser()
    return from_config(parser.instantiate_classes(parser.parse_args(argv)))
