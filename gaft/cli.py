"""``gaft`` command line: LightningCLI for fit/validate/test/predict, argparse for the rest."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

LIGHTNING_COMMANDS = {
    "fit": "train a model from a config (Stage 1 geo-anchored adaptation)",
    "validate": "run the validation loop of a config",
    "test": "run the test loop of a config (Stage 2: the repeated-LOSO hazard protocol)",
    "predict": "run the predict loop of a config (e.g. extract features)",
}


def _lightning_cli_class():
    from lightning.pytorch.cli import LightningCLI

    class GaftCLI(LightningCLI):
        """LightningCLI with gaft's defaults: any LightningModule/DataModule by class_path."""

        def __init__(self, *args, **kwargs) -> None:
            kwargs.setdefault("subclass_mode_model", True)
            kwargs.setdefault("subclass_mode_data", True)
            kwargs.setdefault("save_config_kwargs", {"overwrite": True})
            super().__init__(*args, **kwargs)

        def add_arguments_to_parser(self, parser) -> None:
            hook = getattr(self.model_class, "link_cli_arguments", None)
            if callable(hook):
                hook(parser)

        def _parse_ckpt_path(self) -> None:
            # LightningCLI would re-read the module's saved hyperparameters as config values; in gaft the
            # config on the command line is the authority and a checkpoint only restores state (resume).
            return

        def before_instantiate_classes(self) -> None:
            # SPEC §8: bf16-mixed on a GPU, fp32 on the CPU; one config file serves both
            config = self.config[self.subcommand] if self.subcommand else self.config
            trainer = config.get("trainer")
            if trainer is not None:
                from gaft.modules.precision import effective_precision

                trainer["precision"] = effective_precision(trainer.get("precision"), trainer.get("accelerator"))

    return GaftCLI


def lightning_cli(args: Sequence[str] | None = None, run: bool = True):
    """Build (and by default run) the LightningCLI; ``args`` as for ``LightningCLI(args=...)``."""
    cli_class = _lightning_cli_class()
    if args is not None and list(args) == sys.argv[1:]:
        args = None  # the command line itself: LightningCLI warns when it is given twice
    return cli_class(args=list(args) if args is not None else None, run=run)


def _overview() -> str:
    from gaft import __version__
    from gaft.commands import discover

    lines = [f"gaft {__version__}: Geo-Anchored Fine-Tuning", "", "usage: gaft COMMAND [options]", ""]
    lines.append("training and evaluation (LightningCLI: --config FILE, --print_config, overrides):")
    width = max(len(n) for n in [*LIGHTNING_COMMANDS, *discover()]) + 2
    for name, text in LIGHTNING_COMMANDS.items():
        lines.append(f"  {name:<{width}}{text}")
    lines.append("")
    lines.append("tools:")
    for name, module in discover().items():
        lines.append(f"  {name:<{width}}{getattr(module, 'HELP', '')}")
    lines.append("")
    lines.append("Run 'gaft COMMAND --help' for the options of a command.")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_overview())
        return 0
    if argv[0] in ("-V", "--version"):
        from gaft import __version__

        print(__version__)
        return 0
    if argv[0] in LIGHTNING_COMMANDS:
        lightning_cli(argv)
        return 0

    from gaft.commands import discover

    commands = discover()
    if argv[0] not in commands:
        known = ", ".join([*LIGHTNING_COMMANDS, *commands])
        print(f"gaft: unknown command {argv[0]!r}; known commands: {known}", file=sys.stderr)
        return 2
    module = commands[argv[0]]
    if hasattr(module, "add_arguments") or hasattr(module, "VERBS"):
        from gaft.commands import run_command

        return run_command(argv[0], module, argv[1:])
    if callable(getattr(module, "main", None)):
        # a command with its own parser (e.g. jsonargparse, for class_path configs) takes the raw arguments
        return int(module.main(argv[1:]) or 0)
    parser = argparse.ArgumentParser(prog=f"gaft {argv[0]}", description=getattr(module, "HELP", None))
    module.configure(parser)
    args = parser.parse_args(argv[1:])
    result = module.run(args)
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
