"""Comparing two records (nested JSON-like mappings) key by key.

Every place that refuses to mix work made with other settings (a prior folder, an adapter file, a
checkpoint, an evaluation folder, a study folder) compares what was recorded with what is asked for
here, so that every refusal names the differing keys the same way: ``key: recorded X, requested Y``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

MISSING = "<not set>"


def flatten(value: Any, prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}}`` → ``{"a.b": 1}``; tuples become lists, so a record read back from JSON compares equal."""
    if isinstance(value, Mapping):
        if not value and prefix:
            return {prefix[:-1]: {}}
        out: dict[str, Any] = {}
        for key, item in value.items():
            out.update(flatten(item, f"{prefix}{key}."))
        return out
    if isinstance(value, tuple):
        value = list(value)
    return {prefix[:-1]: value} if prefix else {"": value}


def differing_keys(recorded: Mapping[str, Any], requested: Mapping[str, Any]) -> list[str]:
    """Dotted keys whose values differ (a key missing on one side counts), sorted."""
    a, b = flatten(recorded), flatten(requested)
    return sorted(k for k in set(a) | set(b) if a.get(k, MISSING) != b.get(k, MISSING))


def differences(recorded: Mapping[str, Any], requested: Mapping[str, Any],
                template: str = "{key}: recorded {recorded}, requested {requested}") -> list[str]:
    """One line per differing dotted key, ``key: recorded X, requested Y`` by default (values as ``repr``).

    ``template`` words a line for its context (``"{key}: {recorded} in the file, {requested} here"``).
    """
    a, b = flatten(recorded), flatten(requested)
    return [template.format(key=key, recorded=repr(a.get(key, MISSING)), requested=repr(b.get(key, MISSING)))
            for key in differing_keys(recorded, requested)]


def format_problem(record: object, source: object, kind: str, fmt: str, version: int,
                   required: Sequence[str]) -> str | None:
    """Why ``record`` is not a ``kind`` record (``"format": fmt``, ``"version": version``, the ``required``
    keys), naming ``source``; ``None`` when it is. Each file format raises its own error with the text."""
    if not isinstance(record, Mapping) or record.get("format") != fmt:
        return f"{source} is not a gaft {kind} record (expected \"format\": \"{fmt}\")"
    if record.get("version") != version:
        return f"{source}: {kind} format version {record.get('version')!r}; this gaft reads {version}"
    missing = [k for k in required if k not in record]
    if missing:
        return f"{source}: missing key(s) {', '.join(missing)}"
    return None
