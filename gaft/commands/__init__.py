"""Extra ``gaft`` commands beside LightningCLI's fit/validate/test/predict.

Each module in this package is one command. It defines:

- ``NAME: str`` (defaults to the module name) and ``HELP: str``, a one-line description;
- ``configure(parser: argparse.ArgumentParser) -> None`` adding its arguments;
- ``run(args: argparse.Namespace) -> int | None`` doing the work (import heavy modules inside);
- or, instead of ``configure``/``run``, ``main(argv: list[str]) -> int``, which receives the raw arguments
  (for commands with their own parser, e.g. jsonargparse for ``class_path`` configs).

Modules are discovered by name, so adding a command is adding a file.
"""

from __future__ import annotations

import importlib
import pkgutil
from types import ModuleType


def discover() -> dict[str, ModuleType]:
    commands: dict[str, ModuleType] = {}
    for info in pkgutil.iter_modules(__path__):
        if info.name.startswith("_"):
            continue
        module = importlib.import_module(f"{__name__}.{info.name}")
        commands[getattr(module, "NAME", info.name)] = module
    return dict(sorted(commands.items()))
