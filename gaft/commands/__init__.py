"""Extra ``gaft`` commands beside LightningCLI's fit/validate/test/predict: one module per command.

Every command is a jsonargparse parser, so each takes ``--config FILE`` (YAML, several merge in order),
``--print_config`` and dotted overrides in one flag style (``--protocol.repetitions 10``), like the
Lightning commands. A command module defines:

- ``HELP: str``, its one-line description (``gaft --help`` lists it); the module docstring is the long help;
- ``add_arguments(parser)``: adds its arguments to a ``jsonargparse.ArgumentParser`` that already has
  ``--config``; arguments come from the dataclasses and signatures the code itself uses
  (``parser.add_class_arguments(ProtocolConfig, "protocol")``), so defaults live in one place;
- ``run(cfg) -> int``: does the work from the parsed ``jsonargparse.Namespace``, whose dataclass groups and
  ``class_path`` values are already objects (import heavy modules inside);

or, for a command with verbs (``gaft data index``), ``VERBS: dict[name, Verb]`` instead of the two functions.
A yes/no option is ``type=bool, default=False, nargs="?", const=True``: ``--dry_run`` alone and
``--dry_run true|false`` both work, as every boolean of a config does.
Modules are found by name, so adding a command is adding a file; ``NAME`` overrides the module name.
"""

from __future__ import annotations

import importlib
import pkgutil
from collections.abc import Callable
from dataclasses import dataclass
from types import ModuleType
from typing import Any


@dataclass(frozen=True)
class Verb:
    """One verb of a command: ``gaft COMMAND VERB [options]``."""

    help: str
    add_arguments: Callable[[Any], None]
    run: Callable[[Any], int | None]


def discover() -> dict[str, ModuleType]:
    """``{command name: module}`` of every command module in this package."""
    commands: dict[str, ModuleType] = {}
    for info in pkgutil.iter_modules(__path__):
        if info.name.startswith("_"):
            continue
        module = importlib.import_module(f"{__name__}.{info.name}")
        commands[getattr(module, "NAME", info.name)] = module
    return dict(sorted(commands.items()))


def new_parser(prog: str, description: str | None):
    """A jsonargparse parser with ``--config`` (and so ``--print_config``), as every command has."""
    import argparse

    from jsonargparse import ActionConfigFile, ArgumentParser, DefaultHelpFormatter

    class Formatter(argparse.RawDescriptionHelpFormatter, DefaultHelpFormatter):
        """Keeps the line breaks of a command's description (its examples)."""

    parser = ArgumentParser(prog=prog, description=description, default_meta=False, exit_on_error=False,
                            formatter_class=Formatter)
    parser.add_argument("--config", action=ActionConfigFile, help="config file(s) (YAML), merged in order")
    return parser


def build_parser(name: str, module: ModuleType):
    """The parser of ``gaft NAME``: the module's arguments, or one sub-parser per verb."""
    description = (module.__doc__ or getattr(module, "HELP", "")).strip() or None
    parser = new_parser(f"gaft {name}", description)
    verbs: dict[str, Verb] | None = getattr(module, "VERBS", None)
    if verbs:
        sub = parser.add_subcommands(dest="verb", required=True)
        for verb, spec in verbs.items():
            child = new_parser(f"gaft {name} {verb}", spec.help)
            spec.add_arguments(child)
            sub.add_subcommand(verb, child, help=spec.help)
    else:
        module.add_arguments(parser)
    return parser


def run_command(name: str, module: ModuleType, argv: list[str]) -> int:
    """Parse ``argv`` with the command's parser and run it; returns the exit status."""
    import sys

    from jsonargparse import ArgumentError

    from gaft.errors import config_error, user_error_in

    parser = build_parser(name, module)
    parsed = None
    try:
        parsed = parser.parse_args(argv)
        cfg = parser.instantiate_classes(parsed)  # dataclass groups, class_path values → objects
    except (ArgumentError, ValueError, TypeError) as err:
        # a value the parser or a constructor refused: one line with its key (not jsonargparse's dump); a
        # constructor's own user error (a missing file) already names what is wrong
        located = user_error_in(err) or config_error(err, parsed.as_dict() if parsed is not None else None)
        print(f"gaft {name}: {located or err}\nRun 'gaft {name} --help' for the options.", file=sys.stderr)
        return 2
    verbs: dict[str, Verb] | None = getattr(module, "VERBS", None)
    if verbs:
        verb = cfg.verb
        return int(verbs[verb].run(cfg[verb]) or 0)
    return int(module.run(cfg) or 0)
