"""One schema for the deployment records: ``probe.json`` (the deployable probe) and ``detector.json`` (the bundle).

Every field a reader uses is declared here once, with what it must hold, and :func:`validate` checks a
record against it before anything is built from it. A problem is reported where it is, in one line:
``probe.json: key 'preprocess.size': expected an integer >= 1, got 0``, so a hand-edited, truncated or
hostile record ends in a message that names the key, never in a ``ZeroDivisionError`` deep inside the
model. Values that enter at run time (a fitted threshold, a probe's weights) go through the same checks
(:func:`finite` and :func:`check_finite_tensors`).

Keys a reader does not use (``estimate``'s counts, ``provenance``'s dates) are only required to have the
container type; unknown keys are allowed, so a newer gaft's extra fields do not break an older reader.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch

from gaft.backbone.vit import POS_EMBED_INTERPOLATIONS
from gaft.errors import UserError
from gaft.heads.pooling import POOLING_MODES

Check = Callable[[Any], str | None]  # None: fine; else what was expected
REQUIRED, OPTIONAL = True, False
_SHA256 = re.compile(r"^[0-9a-f]{64}$")


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def integer(low: int | None = None) -> Check:
    """An ``int`` (not a bool, not a float) of at least ``low``."""
    def check(value: Any) -> str | None:
        if isinstance(value, bool) or not isinstance(value, int) or (low is not None and value < low):
            return "an integer" + (f" >= {low}" if low is not None else "")
        return None
    return check


def _list_of(length: int, each: Check, wanted: str) -> Check:
    """A list of ``length`` values, each passing ``each`` (``wanted`` says what one must be)."""
    def check(value: Any) -> str | None:
        if isinstance(value, Sequence) and not isinstance(value, str) and len(value) == length and \
                all(each(v) is None for v in value):
            return None
        return f"a list of {length} values, each {wanted}"
    return check


def integers(length: int, low: int | None = None) -> Check:
    """A list of ``length`` integers, each passing :func:`integer` with ``low``."""
    each = integer(low)
    return _list_of(length, each, each(None))


def number(low: float | None = None, high: float | None = None, positive: bool = False) -> Check:
    """A finite number (``NaN``/``inf`` refused), optionally in ``[low, high]`` or ``> 0``."""
    def check(value: Any) -> str | None:
        ok = _is_number(value) and math.isfinite(value)
        ok = ok and (low is None or value >= low) and (high is None or value <= high) and (not positive or value > 0)
        if ok:
            return None
        where = " > 0" if positive else f" in [{low}, {high}]" if low is not None and high is not None else ""
        return f"a finite number{where}"
    return check


def one_of(*values: Any) -> Check:
    def check(value: Any) -> str | None:
        return None if isinstance(value, str) and value in values else "one of " + ", ".join(map(repr, values))
    return check


def text(value: Any) -> str | None:
    return None if isinstance(value, str) and value else "a non-empty string"


def boolean(value: Any) -> str | None:
    return None if isinstance(value, bool) else "true or false"


def sha256(value: Any) -> str | None:
    return None if isinstance(value, str) and _SHA256.match(value) else "a sha256 (64 lower-case hex digits)"


def mapping(value: Any) -> str | None:
    return None if isinstance(value, Mapping) else "an object"


def numbers(length: int, **bounds: Any) -> Check:
    """A list of ``length`` numbers, each passing :func:`number` with ``bounds``."""
    each = number(**bounds)
    return _list_of(length, each, each(math.nan))


class nullable:  # noqa: N801  (reads like the other checks in a schema)
    """``None`` or what ``inner`` accepts (a check or a nested schema, which may then be ``None`` as a whole)."""

    def __init__(self, inner: Check | dict) -> None:
        self.inner = inner


Schema = dict[str, tuple[Any, bool]]  # key → (check | nested schema | nullable(...), required)

PROBE_SCHEMA: Schema = {
    "format": (one_of("gaft-probe"), REQUIRED),
    "version": (integer(1), REQUIRED),
    "pooling": (one_of(*POOLING_MODES), REQUIRED),
    "dim": (integer(1), REQUIRED),
    "threshold": (number(), REQUIRED),
    "threshold_by": (text, REQUIRED),
    "threshold_rule": (nullable(mapping), OPTIONAL),
    "estimate": (mapping, REQUIRED),
    "method": (nullable(text), OPTIONAL),
    "training": (mapping, OPTIONAL),
    "preprocess": ({"size": (integer(1), REQUIRED), "crop": (integer(1), REQUIRED)}, REQUIRED),
    "provenance": ({"backbone": (mapping, REQUIRED), "adapter": (nullable(mapping), REQUIRED)}, REQUIRED),
}

ARCHITECTURE_SCHEMA: Schema = {
    "img_size": (integer(1), REQUIRED),
    "patch_size": (integer(1), REQUIRED),
    "embed_dim": (integer(1), REQUIRED),
    "depth": (integer(1), REQUIRED),
    "num_heads": (integer(1), REQUIRED),
    "mlp_ratio": (number(positive=True), REQUIRED),
    "eps": (number(positive=True), REQUIRED),
    "num_register_tokens": (integer(0), REQUIRED),
    "pos_embed_interpolation": (one_of(*POS_EMBED_INTERPOLATIONS), REQUIRED),
    "pos_embed_antialias": (boolean, REQUIRED),
    # the weights' stored position grid (rows, cols), when it is not the working grid (docs/method.md §5)
    "pos_embed_grid": (integers(2, low=1), OPTIONAL),
}

ADAPTER_SPEC = nullable(mapping)

GRAPH_SCHEMA: Schema = {
    "file": (text, REQUIRED),
    "sha256": (sha256, REQUIRED),
    "input_size": (numbers(2, low=1, high=1e6), REQUIRED),
}

DETECTOR_SCHEMA: Schema = {
    "format": (one_of("gaft-detector"), REQUIRED),
    "version": (integer(1), REQUIRED),
    "backbone": ({"name": (text, REQUIRED), "architecture": (ARCHITECTURE_SCHEMA, REQUIRED)}, REQUIRED),
    "adapter": (nullable({"kept": (ADAPTER_SPEC, REQUIRED), "merged": (ADAPTER_SPEC, REQUIRED)}), REQUIRED),
    "probe": ({
        "pooling": (one_of(*POOLING_MODES), REQUIRED),
        "dim": (integer(1), REQUIRED),
        "threshold": (number(), REQUIRED),
        "probability_threshold": (number(0.0, 1.0), REQUIRED),
        "threshold_by": (text, REQUIRED),
        "threshold_rule": (nullable(mapping), OPTIONAL),
        "estimate": (mapping, REQUIRED),
    }, REQUIRED),
    "preprocess": ({
        "size": (integer(1), REQUIRED),
        "crop": (integer(1), REQUIRED),
        "mean": (numbers(3), REQUIRED),
        "std": (numbers(3, positive=True), REQUIRED),
    }, REQUIRED),
    "provenance": (mapping, REQUIRED),
    "onnx": (GRAPH_SCHEMA, OPTIONAL),
    "graphs": (mapping, OPTIONAL),
    "check": (mapping, OPTIONAL),
}


def problems(record: Any, schema: Schema, prefix: str = "") -> list[str]:
    """Every place ``record`` breaks ``schema``, as ``key 'a.b': expected X, got Y`` lines."""
    if not isinstance(record, Mapping):
        where = f"key {prefix[:-1]!r}" if prefix else "the record"
        return [f"{where}: expected an object, got {_show(record)}"]
    found: list[str] = []
    for key, (check, required) in schema.items():
        name = prefix + key
        if key not in record:
            if required:
                found.append(f"key {name!r} is missing")
            continue
        value = record[key]
        if isinstance(check, nullable):
            if value is None:
                continue
            check = check.inner
        if isinstance(check, dict):
            found += problems(value, check, name + ".")
        elif (expected := check(value)) is not None:
            found.append(f"key {name!r}: expected {expected}, got {_show(value)}")
    return found


def validate(record: Any, schema: Schema, source: object, error: type[UserError]) -> dict[str, Any]:
    """``record`` if it fits ``schema``; else ``error`` naming ``source`` and every misplaced key on one line."""
    found = problems(record, schema)
    if found:
        raise error(f"{source}: " + "; ".join(found))
    return record  # type: ignore[return-value]


def architecture_problem(arch: Mapping[str, Any]) -> str | None:
    """What no ViT can be built with although each value is in range (a grid that is not whole, ...)."""
    if arch["img_size"] % arch["patch_size"]:
        return (f"key 'backbone.architecture.img_size': {arch['img_size']} is not a multiple of patch_size "
                f"{arch['patch_size']}")
    if arch["embed_dim"] % arch["num_heads"]:
        return (f"key 'backbone.architecture.embed_dim': {arch['embed_dim']} is not a multiple of num_heads "
                f"{arch['num_heads']}")
    return None


def finite(value: Any, key: str, source: object, error: type[UserError]) -> float:
    """``value`` as a float when it is a finite number; else ``error`` naming ``key`` where it enters."""
    if not _is_number(value) or not math.isfinite(float(value)):
        raise error(f"{source}: key {key!r} must be a finite number, got {_show(value)}")
    return float(value)


def check_finite_tensors(tensors: Mapping[str, torch.Tensor], source: object, error: type[UserError]) -> None:
    """Refuse tensors holding NaN or ±inf, naming the first keys (a NaN weight would silence every alarm)."""
    bad = [key for key, t in tensors.items() if t.is_floating_point() and not bool(torch.isfinite(t).all())]
    if bad:
        more = f" and {len(bad) - 5} more" if len(bad) > 5 else ""
        raise error(f"{source}: non-finite values (NaN or inf) in tensor(s) {', '.join(sorted(bad)[:5])}{more}")
