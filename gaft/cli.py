"""``gaft`` command line (wiring only): LightningCLI for fit/validate/test/predict, jsonargparse for the rest."""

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


def lightning_cli(args: Sequence[str] | None = None, run: bool = True):
    """The LightningCLI of :mod:`gaft.pipelines.lightning` (imported only when a Lightning command runs)."""
    from gaft.pipelines.lightning import lightning_cli as build

    return build(args, run)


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
