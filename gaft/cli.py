"""``gaft`` command line (wiring only): LightningCLI for fit/validate/test/predict, jsonargparse for the rest."""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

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
    from gaft.commands import discover
    from gaft.version import __version__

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
    """Run ``gaft ARGV``; returns the exit status. A user error ends the command with its message on stderr
    (exit 2) instead of a traceback; ``--debug`` anywhere in ARGV shows the traceback."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    argv = [a for a in argv if a != "--debug"]
    if not argv or argv[0] in ("-h", "--help"):
        print(_overview())
        return 0
    if argv[0] in ("-V", "--version"):
        from gaft.version import __version__

        print(__version__)
        return 0
    from gaft.config_files import resolve_config_args

    argv = resolve_config_args(argv)  # configs/... by name, also from an installed package
    try:
        _check_config_files(argv)
        return _dispatch(argv)
    except KeyboardInterrupt:
        print(f"gaft {argv[0]}: interrupted", file=sys.stderr)
        return 130
    except Exception as error:
        from gaft.errors import config_error, user_error_in

        cause = user_error_in(error) or config_error(error)
        if debug or cause is None:
            raise
        print(f"gaft {argv[0]}: {_describe(cause)}\n(run with --debug for the traceback)", file=sys.stderr)
        return 2


def _describe(error: BaseException) -> str:
    """The one line a user error becomes; file-system errors say what the path should have been."""
    import errno

    if not isinstance(error, OSError) or not error.filename:
        return str(error)
    expected = {errno.EEXIST: "exists and is not a folder (expected a folder, or a path to create one)",
                errno.ENOTDIR: "a part of this path is a file (expected folders)",
                errno.EACCES: "permission denied (expected a readable, writable location)",
                errno.EROFS: "read-only file system (expected a writable location)",
                errno.ENOENT: "does not exist",
                errno.EISDIR: "is a folder (expected a file)"}
    return f"{error.filename}: {expected.get(error.errno, error.strerror or str(error))}"


def _check_config_files(argv: list[str]) -> None:
    """Every ``--config FILE`` given is a YAML mapping; the parser would report a list or a syntax error
    without naming the file ("Unexpected config: - a list")."""
    import yaml

    from gaft.errors import ConfigError

    values = [b for a, b in zip(argv, argv[1:], strict=False) if a == "--config"]
    values += [a.removeprefix("--config=") for a in argv if a.startswith("--config=")]
    for value in values:
        path = Path(value)
        if not path.is_file():
            continue  # a missing file is the parser's to report (it names it)
        try:
            loaded = yaml.safe_load(path.read_text(encoding="utf-8"))
        except UnicodeDecodeError as err:
            raise ConfigError(f"{path}: not UTF-8 text (byte {err.start}); a config file is YAML") from err
        except yaml.YAMLError as err:
            mark = getattr(err, "problem_mark", None)
            where = f" (line {mark.line + 1})" if mark is not None else ""
            raise ConfigError(f"{path}: not valid YAML{where}: {getattr(err, 'problem', None) or err}") from err
        if loaded is not None and not isinstance(loaded, dict):
            raise ConfigError(f"{path}: a config file holds a mapping of keys (key: value), this one holds a "
                              f"{type(loaded).__name__}")


def _dispatch(argv: list[str]) -> int:
    if argv[0] in LIGHTNING_COMMANDS:
        lightning_cli(argv)
        return 0
    from gaft.commands import discover, run_command

    commands = discover()
    if argv[0] not in commands:
        known = ", ".join([*LIGHTNING_COMMANDS, *commands])
        print(f"gaft: unknown command {argv[0]!r}; known commands: {known}", file=sys.stderr)
        return 2
    return run_command(argv[0], commands[argv[0]], argv[1:])


if __name__ == "__main__":
    sys.exit(main())
