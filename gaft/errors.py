"""What a user error is: bad input whose message already names the file, the line or the key.

The command line (:mod:`gaft.cli`) ends a command that raised one with that message on one line and a
non-zero exit, not a traceback (``--debug`` shows the traceback). The error classes of the layers derive
from :class:`UserError` (and from ``ValueError``, which their callers may catch); file-system errors
(``OSError``: a missing file, a folder that is a file, no permission) count as user errors too.
"""

from __future__ import annotations


class UserError(Exception):
    """Bad input, described by the message (file, line or key, and what was expected)."""


def user_error_in(error: BaseException) -> BaseException | None:
    """The user error that ``error`` is or wraps (through ``__cause__``/``__context__``), or ``None``.

    Config parsers and Lightning wrap an error raised while building an object; its own message is the
    one that names the problem, so the innermost user error of the chain is returned.
    """
    found, seen = None, set()
    while error is not None and id(error) not in seen:
        seen.add(id(error))
        if isinstance(error, UserError | OSError):
            found = error
        error = error.__cause__ or error.__context__
    return found


class ConfigError(UserError, ValueError):
    """A config value the parser or a constructor refused; the message is ``key: reason`` on one line."""


# Lines of a jsonargparse message that are its scaffolding, not a reason (the Union dump of every setting).
_SCAFFOLD = ("Does not validate against any of the Union subtypes", "Subtypes:", "Errors:", "Given value type:",
             "Given value:", "- Expected a <class 'NoneType'>", "Expected a <class 'NoneType'>")


def config_error(error: BaseException, config: dict | None = None) -> ConfigError | None:
    """The one-line :class:`ConfigError` behind a config parser's error, or ``None`` if it is not one.

    jsonargparse reports a refused value as a dump: "Does not validate against any of the Union subtypes …
    Given value: Namespace(…every setting…)", the reason buried inside. A refusal at parse time (wrong type,
    unknown option) is read from that text: the innermost reason and the ``Parser key`` path above it. A
    constructor's refusal (``lr must be > 0``) is the innermost exception of the chain; its key is the config
    node (``class_path``) of the object whose ``__init__`` raised it, narrowed to the argument the reason
    names, found in ``config`` (the parsed config as a dict); any other exception of a constructor (an
    ``ImportError``, an ``AttributeError``) is a bug and keeps its traceback. A :class:`UserError` in the
    chain is left to :func:`user_error_in`: its message already names its file or key.
    """
    chain = _chain(error)
    if not any(_from_parser(e) for e in chain) or any(isinstance(e, UserError | OSError) for e in chain):
        return None
    inner = next((e for e in reversed(chain) if not _from_parser(e)), None)
    if inner is not None and not isinstance(inner, ValueError):
        return None  # an ImportError, AttributeError, ... inside a constructor is a bug: its traceback stays
    if inner is not None:
        reason = str(inner).strip().splitlines()[0] if str(inner).strip() else type(inner).__name__
        key = _owner_key(inner, reason, config or {})
    else:
        key, reason = _parse_message(str(chain[0]))
    if not key or _names(reason, key):
        return ConfigError(reason)
    return ConfigError(f"{key}: {reason}")


def _chain(error: BaseException) -> list[BaseException]:
    chain, seen = [], set()
    while error is not None and id(error) not in seen:
        seen.add(id(error))
        chain.append(error)
        error = error.__cause__ or error.__context__
    return chain


def _from_parser(error: BaseException) -> bool:
    """Raised by jsonargparse itself (its error type, or its code at the top of the traceback)."""
    if type(error).__module__.startswith("jsonargparse") or type(error).__name__ == "ArgumentError":
        return True
    tb = error.__traceback__
    while tb is not None and tb.tb_next is not None:
        tb = tb.tb_next
    return tb is not None and "jsonargparse" in tb.tb_frame.f_code.co_filename


def _parse_message(message: str) -> tuple[str, str]:
    """``(key, innermost reason)`` of a jsonargparse message: its deepest non-scaffold line, and the
    ``Parser key "…"`` lines that enclose it (by indentation)."""
    keys: list[tuple[int, str]] = []  # (indent, key) of the enclosing Parser key lines
    best: tuple[int, str, list[str]] | None = None
    given = ""  # the refused value, where the dump shows it short ("Given value: abc", not a Namespace)
    for line in message.splitlines():
        text, indent = line.strip(), len(line) - len(line.lstrip())
        value = text.removeprefix("Given value: ") if text.startswith("Given value: ") else ""
        if value and len(value) <= 80 and not value.startswith(("Namespace(", "{", "[", "NestedArg(")):
            given = value
        if not text or text.startswith(_SCAFFOLD) or text.lstrip("- ").startswith("Problem with given class_path"):
            continue
        while keys and keys[-1][0] >= indent:
            keys.pop()
        if text.startswith('Parser key "') and text.endswith(":"):
            keys.append((indent, text[len('Parser key "'):-2]))
            continue
        if text.startswith('Parser key "'):  # 'Parser key "x": reason' on one line
            name, _, text = text[len('Parser key "'):].partition('":')
            keys.append((indent, name))
        if best is None or indent > best[0]:
            best = (indent, text.lstrip("- ").strip(), [k for _, k in keys])
    if best is None:
        return "", message.strip().splitlines()[0] if message.strip() else "invalid config"
    reason = best[1] if not given or "got" in best[1].lower() else f"{best[1].rstrip('.')}, got {given}"
    return ".".join(best[2]), reason


def _owner_key(inner: BaseException, reason: str, config: dict) -> str:
    """The config key of the value ``inner`` refused: the node whose class raised it, then its argument named
    in ``reason``; ``""`` when no node of ``config`` built the raising object."""
    nodes = dict(_class_nodes(config, ""))
    owner = ""
    tb = inner.__traceback__
    while tb is not None:  # outermost → innermost: the deepest matching frame wins
        this = tb.tb_frame.f_locals.get("self")
        name = f"{type(this).__module__}.{type(this).__qualname__}" if this is not None else ""
        owner = next((key for key, (path, _) in nodes.items() if path == name), owner)
        tb = tb.tb_next
    if not owner:
        return ""
    prefix = owner if "." not in owner else f"{owner}.init_args"
    named = [key for key in _keys(nodes[owner][1], prefix) if _names(reason, key.rpartition(".")[2])]
    return max(named, key=lambda key: key.count("."), default=owner)


def _class_nodes(value, key: str):
    """``(key, (class_path, init_args))`` of every ``class_path`` node under ``value``; keys skip the
    ``init_args`` level of a top-level group (``model.lr``, as typed on the command line)."""
    if isinstance(value, dict):
        if isinstance(value.get("class_path"), str):
            yield key, (value["class_path"], value.get("init_args") or {})
            inner = key if "." not in key else f"{key}.init_args"
            for name, child in (value.get("init_args") or {}).items():
                yield from _class_nodes(child, f"{inner}.{name}")
            return
        for name, child in value.items():
            yield from _class_nodes(child, f"{key}.{name}" if key else str(name))
    elif isinstance(value, list):
        for i, child in enumerate(value):
            yield from _class_nodes(child, f"{key}.{i}")


def _keys(args: dict, prefix: str):
    """Every dotted key of a node's arguments (nested groups included, nested class_path nodes excluded)."""
    for name, value in args.items():
        yield f"{prefix}.{name}"
        if isinstance(value, dict) and "class_path" not in value:
            yield from _keys(value, f"{prefix}.{name}")


def _names(reason: str, word: str) -> bool:
    """``reason`` names ``word`` as a word (a plural key also by its singular: targets → "target 'x'")."""
    import re

    forms = {word, word[:-1]} if len(word) > 3 and word.endswith("s") else {word}
    return any(re.search(rf"(?<![\w.]){re.escape(form)}(?![\w])", reason) for form in forms)
