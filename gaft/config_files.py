"""Config files by name: ``configs/probe/gaft.yaml`` works from a clone and from an installed package alike.

The repository's ``configs/`` travels inside the package (``gaft/configs``, package data), so a user who ran
``pip install .`` (not editable) and has no clone can still write ``--config configs/probe/gaft.yaml`` or name
a study file. A path that exists is used as given; otherwise a path that starts with ``configs/`` is looked up
among the packaged files. Anything else is returned unchanged, and the parser that opens it reports it.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

PACKAGED = Path(__file__).resolve().parent / "configs"
PREFIX = "configs"


def resolve_config(value: str) -> str:
    """``value`` itself when it names an existing file (or is not a path), else the packaged file of that name."""
    path = Path(value)
    if path.exists() or path.is_absolute() or not path.parts or path.parts[0] != PREFIX:
        return value
    packaged = PACKAGED.joinpath(*path.parts[1:])
    return str(packaged) if packaged.is_file() else value


def resolve_config_args(argv: Sequence[str]) -> list[str]:
    """``argv`` with every ``--config FILE`` / ``--config=FILE`` value resolved by :func:`resolve_config`."""
    out, after_flag = [], False
    for arg in argv:
        if after_flag:
            arg, after_flag = resolve_config(arg), False
        elif arg == "--config":
            after_flag = True
        elif arg.startswith("--config="):
            arg = "--config=" + resolve_config(arg.removeprefix("--config="))
        out.append(arg)
    return out
