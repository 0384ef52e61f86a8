"""The LightningCLI behind ``gaft fit|validate|test|predict``.

Any LightningModule and DataModule by ``class_path`` (Stage 1: :class:`gaft.modules.stage1.GeoAnchoredAdaptation`
on a :class:`gaft.data.forent_datamodule.ForEntDataModule`). ``test`` and ``predict`` of a
:class:`gaft.modules.extractor.HazardFeatureExtractor` hand over to the Stage 2 runner
(:class:`gaft.pipelines.hazard.Stage2Runner`): features (cached), feature files and, for ``test``, the
repeated-LOSO protocol.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from lightning.pytorch.callbacks import Callback
from lightning.pytorch.cli import LightningCLI, SaveConfigCallback

from gaft.errors import UserError, config_error
from gaft.io import atomic_write
from gaft.modules.extractor import HazardFeatureExtractor
from gaft.modules.precision import effective_precision
from gaft.records import differences

# Settings that change how a fit computes, compared on resume; the rest (workers, logging, progress bars,
# max_epochs, which is how a fit is extended) may change freely.
RESUME_CHECKED = ("model", "data", "seed_everything", "trainer.accumulate_grad_batches", "trainer.gradient_clip_val",
                  "trainer.precision")
RESUME_FREE = {"num_workers", "pin_memory", "preview_every_n_steps", "preview_frames"}


class ResumeMismatchError(UserError, ValueError):
    """``--ckpt_path`` names a checkpoint of a fit with other settings."""


class CheckpointFileError(UserError, ValueError):
    """``--ckpt_path`` names a file that is not a readable Lightning checkpoint (truncated, an adapter file)."""


class AdapterRecordError(UserError, ValueError):
    """``--model.adapter`` names an adapter file without its JSON record beside it."""


class SaveConfig(SaveConfigCallback):
    """``config.yaml`` of the run: in the log folder, or in ``model.out_dir`` for a Stage 2 evaluation.

    An evaluation writes nothing outside its output folder (a shared ``default_root_dir`` would hold the
    config of whichever run came last); the CLI writes it there itself, also when every feature is cached
    and no loop runs.
    """

    def setup(self, trainer, pl_module, stage: str) -> None:
        if not isinstance(pl_module, HazardFeatureExtractor):
            super().setup(trainer, pl_module, stage)

    def write(self, folder: Path) -> Path:
        return atomic_write(Path(folder) / self.config_filename, self.parser.dump(self.config, skip_none=False))


class GaftCLI(LightningCLI):
    """LightningCLI with gaft's defaults: any LightningModule/DataModule by class_path."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("subclass_mode_model", True)
        kwargs.setdefault("subclass_mode_data", True)
        kwargs.setdefault("save_config_kwargs", {"overwrite": True})
        kwargs.setdefault("save_config_callback", SaveConfig)
        super().__init__(*args, **kwargs)

    # a refused value is one located line (gaft.errors.config_error), not jsonargparse's dump --------
    def init_parser(self, **kwargs: Any):
        kwargs.setdefault("exit_on_error", False)  # parse errors reach the CLI boundary as exceptions
        return super().init_parser(**kwargs)

    def instantiate_classes(self) -> None:
        try:
            super().instantiate_classes()
        except (ValueError, TypeError) as err:
            config = self.config.get(self.subcommand) if self.subcommand else self.config
            located = config_error(err, config.as_dict() if config is not None else None)
            if located is None:
                raise
            raise located from err

    def add_arguments_to_parser(self, parser) -> None:
        parser.add_argument("--allow_changed_settings", type=bool, default=False,
                            help="resume (--ckpt_path) although model or data settings differ from the checkpoint's; "
                                 "the values given here win")
        parser.add_argument("--allow_adapter_without_json", type=bool, default=False,
                            help="evaluate an adapter file whose JSON record (NAME.json) is missing, trusting the "
                                 "record in its safetensors header")
        hook = getattr(self.model_class, "link_cli_arguments", None)
        if callable(hook):
            hook(parser)

    # resuming: the checkpoint's settings must be the requested ones ------------------------------
    def parse_arguments(self, parser, args) -> None:
        super().parse_arguments(parser, args)
        self._requested = None
        sub = self.config.get("subcommand")
        if sub is not None and not self.config[sub].get("allow_adapter_without_json"):
            _check_adapter_records(self.config[sub].get("model"))
        if sub != "fit":
            return
        config = self.config[sub]
        ckpt_path = config.get("ckpt_path")
        if not ckpt_path or not Path(ckpt_path).is_file():
            return
        recorded = _recorded_config(Path(ckpt_path))
        requested = config.as_dict()
        trainer = requested.get("trainer") or {}
        if "precision" in trainer:  # compared as it will run (the record holds the effective precision)
            trainer["precision"] = effective_precision(trainer["precision"], trainer.get("accelerator"), False)
        requested = _checked(requested)
        if recorded is None:
            return
        changed = differences(_checked(recorded), requested)
        if changed and not config.get("allow_changed_settings"):
            raise ResumeMismatchError(
                f"{ckpt_path} was trained with other settings; resume with the same settings, or pass "
                "--allow_changed_settings true to continue with the new ones. Differing: " + "; ".join(changed))
        # LightningCLI applies the checkpoint's model hyperparameters over the command line next; what the
        # user asked for is put back before anything is built
        self._requested = config.get("model").clone() if changed else None

    def before_instantiate_classes(self) -> None:
        # bf16-mixed on a GPU, fp32 on the CPU (docs/method.md §8): one config file serves both
        config = self.config[self.subcommand] if self.subcommand else self.config
        if getattr(self, "_requested", None) is not None:
            config["model"] = self._requested
        trainer = config.get("trainer")
        if trainer is not None:
            trainer["precision"] = effective_precision(trainer.get("precision"), trainer.get("accelerator"))

    def after_instantiate_classes(self) -> None:
        if self.subcommand == "fit" and self.save_config_callback is not None:
            # plain JSON values only: a checkpoint must load with weights_only=True
            config = json.loads(json.dumps(self.config[self.subcommand].as_dict(), default=str))
            config.pop("config", None)
            self.trainer.callbacks.append(RecordConfig(config))

    # Stage 2: the extractor's run is the Stage 2 runner's -------------------------------------------
    def test(self, model, datamodule=None, ckpt_path=None, **kwargs: Any) -> None:
        if isinstance(model, HazardFeatureExtractor):
            runner = self._stage2(model)
            runner.check_folder()  # before config.yaml
            self._save_config(runner.out_dir)
            runner.evaluate(datamodule, ckpt_path=ckpt_path)
            return
        self.trainer.test(model, datamodule=datamodule, ckpt_path=ckpt_path, **kwargs)

    def predict(self, model, datamodule=None, ckpt_path=None, **kwargs: Any) -> None:
        if isinstance(model, HazardFeatureExtractor):
            runner = self._stage2(model)
            self._save_config(runner.out_dir)
            runner.extract(datamodule, loop="predict", ckpt_path=ckpt_path)
            return
        self.trainer.predict(model, datamodule=datamodule, ckpt_path=ckpt_path, **kwargs)

    def _stage2(self, model: HazardFeatureExtractor):
        from gaft.pipelines.hazard import Stage2Runner

        return Stage2Runner(model, self.trainer)

    def _save_config(self, folder: Path) -> None:
        callback = next((c for c in self.trainer.callbacks if isinstance(c, SaveConfig)), None)
        if callback is not None and self.trainer.is_global_zero:
            callback.write(folder)


class RecordConfig(Callback):
    """Puts the fit's config (as given to the CLI) into every checkpoint, so a resume can be compared with it."""

    def __init__(self, config: dict[str, Any]) -> None:
        self.config = config

    def on_save_checkpoint(self, trainer, pl_module, checkpoint: dict[str, Any]) -> None:
        checkpoint.setdefault("gaft", {})["config"] = self.config


def _recorded_config(path: Path) -> dict[str, Any] | None:
    with open(path, "rb") as handle:
        start = handle.read(9)
    if path.name.endswith(".safetensors") or start[8:9] == b"{":  # safetensors: u64 header length, then JSON
        raise CheckpointFileError(f"{path}: a safetensors file (an adapter?), not a Lightning checkpoint; --ckpt_path "
                                  "takes a .ckpt written by gaft fit (an adapter is evaluated by gaft test "
                                  "--model.adapter FILE)")
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # a truncated or foreign file: say so in one line instead of a pickle traceback
        first = str(err).strip().splitlines()[0] if str(err).strip() else ""
        detail = f" ({first})" if first and len(first) <= 120 and "weights_only" not in first else ""
        raise CheckpointFileError(f"{path}: not a readable Lightning checkpoint, truncated or another kind of "
                                  f"file{detail}; --ckpt_path takes a .ckpt written by gaft fit") from err
    if not isinstance(checkpoint, dict):
        raise CheckpointFileError(f"{path}: not a Lightning checkpoint (it holds a {type(checkpoint).__name__})")
    return (checkpoint.get("gaft") or {}).get("config")


def _check_adapter_records(model: Any) -> None:
    """Every adapter file the model config names has its JSON record beside it (docs/method.md §14 D9.14).

    The record says what the adapter was trained on; Stage 2 compares it with the run's backbone and the
    study's provenance reads it, so a file whose record was lost (a copy of the ``.safetensors`` alone, a
    deleted ``.json``) is refused unless ``--allow_adapter_without_json`` trusts its header's copy.
    """
    from gaft.adapters.io import json_path

    if not hasattr(model, "get"):
        return
    args = model.get("init_args") or model  # a class_path node, or the arguments themselves
    adapter = args.get("adapter") if hasattr(args, "get") else None
    if isinstance(adapter, str) and Path(adapter).is_file() and not json_path(adapter).is_file():
        raise AdapterRecordError(f"{json_path(adapter)}: missing, the JSON record of the adapter file {adapter} "
                                 "(what it was trained on); copy it beside the .safetensors, or pass "
                                 "--allow_adapter_without_json true to trust the record in the file's header")


def _checked(config: dict[str, Any]) -> dict[str, Any]:
    """The part of a fit config that a resume must keep (see :data:`RESUME_CHECKED`)."""
    out: dict[str, Any] = {}
    for key in RESUME_CHECKED:
        value: Any = config
        for part in key.split("."):
            value = value.get(part) if isinstance(value, dict) else None
        out[key] = _drop_free(value)
    return out


def _drop_free(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _drop_free(v) for k, v in value.items() if k not in RESUME_FREE}
    return value


def lightning_cli(args: Sequence[str] | None = None, run: bool = True) -> GaftCLI:
    """Build (and by default run) the LightningCLI; ``args`` as for ``LightningCLI(args=...)``."""
    if args is not None and list(args) == sys.argv[1:]:
        args = None  # the command line itself: LightningCLI warns when it is given twice
    return GaftCLI(args=list(args) if args is not None else None, run=run)
