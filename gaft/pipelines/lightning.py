"""The LightningCLI behind ``gaft fit|validate|test|predict``.

Any LightningModule and DataModule by ``class_path`` (Stage 1: :class:`gaft.modules.stage1.GeoAnchoredAdaptation`
on a :class:`gaft.data.forent_datamodule.ForEntDataModule`). ``test`` and ``predict`` of a
:class:`gaft.modules.extractor.HazardFeatureExtractor` run the Stage 2 pipeline
(:func:`gaft.pipelines.hazard.evaluate` / :func:`gaft.pipelines.hazard.extract_features`): features
(cached), feature files and, for ``test``, the repeated-LOSO protocol.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from typing import Any

from lightning.pytorch.cli import LightningCLI

from gaft.modules.extractor import HazardFeatureExtractor
from gaft.modules.precision import effective_precision


class GaftCLI(LightningCLI):
    """LightningCLI with gaft's defaults: any LightningModule/DataModule by class_path."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("subclass_mode_model", True)
        kwargs.setdefault("subclass_mode_data", True)
        kwargs.setdefault("save_config_kwargs", {"overwrite": True})
        super().__init__(*args, **kwargs)

    def add_arguments_to_parser(self, parser) -> None:
        hook = getattr(self.model_class, "link_cli_arguments", None)
        if callable(hook):
            hook(parser)

    def before_instantiate_classes(self) -> None:
        # bf16-mixed on a GPU, fp32 on the CPU (docs/method.md §8): one config file serves both
        config = self.config[self.subcommand] if self.subcommand else self.config
        trainer = config.get("trainer")
        if trainer is not None:
            trainer["precision"] = effective_precision(trainer.get("precision"), trainer.get("accelerator"))

    # Stage 2: the loops of the extractor feed the evaluation pipeline ----------------------------
    def test(self, model, datamodule=None, ckpt_path=None, **kwargs: Any) -> None:
        if isinstance(model, HazardFeatureExtractor):
            from gaft.pipelines.hazard import evaluate

            evaluate(self.trainer, model, datamodule, ckpt_path=ckpt_path)
            return
        self.trainer.test(model, datamodule=datamodule, ckpt_path=ckpt_path, **kwargs)

    def predict(self, model, datamodule=None, ckpt_path=None, **kwargs: Any) -> None:
        if isinstance(model, HazardFeatureExtractor):
            from gaft.pipelines.hazard import extract_features

            extract_features(self.trainer, model, datamodule, loop="predict", ckpt_path=ckpt_path)
            return
        self.trainer.predict(model, datamodule=datamodule, ckpt_path=ckpt_path, **kwargs)


def lightning_cli(args: Sequence[str] | None = None, run: bool = True) -> GaftCLI:
    """Build (and by default run) the LightningCLI; ``args`` as for ``LightningCLI(args=...)``."""
    if args is not None and list(args) == sys.argv[1:]:
        args = None  # the command line itself: LightningCLI warns when it is given twice
    return GaftCLI(args=list(args) if args is not None else None, run=run)
