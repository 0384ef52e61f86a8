"""The study file as dataclasses, parsed by jsonargparse as every command's options are.

:class:`StudyFile` is the top level of a study file and :class:`Entry` one entry of its ``methods``; their
fields are the file's keys, their types what each key accepts, their defaults what a file leaves out. A
wrong type or an unknown key is refused by jsonargparse and reported, through
:func:`gaft.errors.config_error`, as one line naming the file and the key; each entry is parsed on its own
so the message names its index (``methods[2].kind``). What types cannot say (the keys a
kind of entry needs or forbids, references between entries, the ranges of the protocol and of the ``slurm``
resources) is checked by :mod:`~gaft.pipelines.study.schema` on the parsed dataclasses.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass, field, is_dataclass
from functools import cache
from typing import Any, Literal, TypedDict, get_type_hints

from jsonargparse.typing import NonNegativeInt, PositiveInt

from gaft.errors import UserError, config_error
from gaft.pipelines.study.values import merge, nest

KINDS = ("frozen", "gaft", "supervised")
STEP_KINDS = ("stage1", "probe", "supervised")  # the kinds of step: keys of ``overrides`` and ``slurm``


class StudyError(UserError, ValueError):
    """A study file is malformed, or a study folder holds a study with other settings."""


@dataclass(frozen=True)
class DataPaths:
    """``data``: the Stage 1 RGB-D set (needed by gaft entries) and the hazard set (required)."""

    traversal: str | None = None
    hazard: str | None = None


@dataclass(frozen=True)
class BackboneChoice:
    """``backbone``: given to every step; ``None`` leaves the configs' values."""

    name: str | None = None
    weights: str | None = None


@dataclass(frozen=True)
class ReportSettings:
    """``report``: arguments of :func:`gaft.evaluation.report.build_report`."""

    reference: str = "gaft_qkv_mlp"
    draws: PositiveInt = 10_000
    seed: NonNegativeInt = 0


class StepOverrides(TypedDict, total=False):
    """``overrides``: values over the config files of every step of a kind (nested or dotted config keys).

    A typed mapping rather than a group, so that an unknown kind is refused even with no values under it."""

    stage1: dict[str, Any]  # gaft fit
    probe: dict[str, Any]  # gaft test (Stage 2)
    supervised: dict[str, Any]  # gaft supervised


@dataclass(frozen=True)
class StudyFile:
    """The top level of a study file (see :mod:`~gaft.pipelines.study.schema` for what each key becomes)."""

    name: str | None = None  # default: the file's stem
    out: str | None = None  # the study folder (required)
    data: DataPaths = field(default_factory=DataPaths)
    backbone: BackboneChoice = field(default_factory=BackboneChoice)
    seeds: int | list[int] | str = 1  # a count (0..N-1), a list of distinct seeds, or "0,4"
    protocol: dict[str, Any] | None = None  # ProtocolConfig fields of every evaluation
    report: ReportSettings = field(default_factory=ReportSettings)
    overrides: StepOverrides | None = None
    # job resources by step kind: its keys (SLURM_KEYS) and the kinds' own sections are checked by the schema
    slurm: dict[str, Any] | None = None
    methods: list[dict[str, Any]] | None = None  # each parsed as an Entry, so its message names its index


@dataclass(frozen=True)
class Entry:
    """One entry of ``methods`` as written; ``None`` is "not given" (which keys a kind needs is the schema's)."""

    name: str
    kind: Literal["frozen", "gaft", "supervised"]
    id: str | None = None
    probe: str | None = None  # frozen, gaft: the Stage 2 config
    probe_overrides: dict[str, Any] | None = None
    stage1: str | list[str] | None = None  # gaft: Stage 1 configs, stacked in order
    stage1_overrides: dict[str, Any] | None = None
    stage1_of: str | None = None  # gaft, instead of stage1: the id of the entry whose adapters it evaluates
    config: str | None = None  # supervised: the baseline's config
    overrides: dict[str, Any] | None = None
    group: str | int | float | None = None  # with setting: a Table 3 row
    setting: str | int | float | None = None
    seeds: int | list[int] | str | None = None  # default: the study's


@cache
def _parser(cls: type):
    from jsonargparse import ArgumentParser

    parser = ArgumentParser(exit_on_error=False, default_meta=False)
    parser.add_class_arguments(cls)
    return parser


def _located(error: BaseException, where: str) -> StudyError:
    """jsonargparse's refusal as one line under ``where``: ``t.yaml: methods[0].kind: reason``."""
    message = str(config_error(error) or str(error).strip().splitlines()[0])
    given = re.search(r"Given value type: <class '(\w+)'>", str(error))  # the innermost refused value's type
    if given and "got" not in message.lower() and " Expected a " in f" {message}":
        message = f"{message}, got {given[1]}"
    key = re.match(r"[\w.]+(?=: )", message)
    joiner = "." if key and where.endswith("]") else ": "
    return StudyError(f"{where}{joiner}{message}")


def _build(cls: type, raw: Mapping[str, Any], where: str):
    """``cls`` from ``raw`` through its jsonargparse parser."""
    from jsonargparse import ArgumentError

    parser = _parser(cls)
    try:
        built = cls(**parser.instantiate(parser.parse_object(dict(raw))).as_dict())
    except (ArgumentError, ValueError, TypeError) as err:
        raise _located(err, where) from err
    _refuse_unknown(raw, cls, where)
    return built


def _refuse_unknown(raw: Mapping[str, Any], cls: type, where: str, group: str = "") -> None:
    """jsonargparse drops an unknown key whose value is an empty mapping (``args: {}``): refuse it as it
    refuses the others."""
    hints = get_type_hints(cls)
    for key, value in raw.items():
        name = str(key).split(".")[0]
        if name not in hints:
            raise StudyError(f"{where}: Group '{group}' does not accept option '{key}'" if group
                             else f"{where}: Option '{key}' is not accepted")
        if is_dataclass(hints[name]) and isinstance(value, Mapping):
            _refuse_unknown(value, hints[name], where, f"{group}.{name}" if group else name)


def read_study_file(raw: Any, source: str, overrides: Mapping[str, Any] | None = None
                    ) -> tuple[StudyFile, tuple[Entry, ...]]:
    """The study file and its entries, parsed, with ``overrides`` over the file.

    ``overrides`` (nested, or by dotted key) are merged key by key into the file's values before the parse, as
    a step's values are layered (:func:`~gaft.pipelines.study.values.merge`): a jsonargparse flag into a
    mapping would replace the whole entry it names (``overrides.stage1``), not the one key it sets."""
    if not isinstance(raw, Mapping):
        raise StudyError(f"{source}: expected a mapping at the top level")
    given = {key: value for key, value in (overrides or {}).items() if value is not None}
    study = _build(StudyFile, merge(raw, nest(given)) if given else raw, source)
    if not isinstance(study.methods, list) or not study.methods:
        raise StudyError(f"{source}: 'methods' must be a non-empty list of entries")
    entries = []
    for i, item in enumerate(study.methods):
        where = f"{source}: methods[{i}]"
        if not isinstance(item, Mapping):
            raise StudyError(f"{where}: expected a mapping with name and kind, got {item!r}")
        entries.append(_build(Entry, item, where))
    return study, tuple(entries)
