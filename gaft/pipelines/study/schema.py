"""The study file (``configs/study/*.yaml``): what a study runs, checked with errors that name the file and key.

Top-level keys::

    name: demo                      # default: the file's stem
    out: runs/study/demo            # the study folder (required)
    data: {traversal: DIR, hazard: DIR}      # Stage 1 RGB-D set (needed by gaft entries), hazard set (required)
    backbone: {name: dinov2_vits14, weights: FILE}   # given to every step; null leaves the configs' values
    seeds: 10                       # a count (0..N-1) or a list of distinct seeds
    protocol: {repetitions: 50, seed: 0, folds: 5}   # fields of gaft.evaluation.protocol.ProtocolConfig
    report: {reference: gaft_qkv_mlp, draws: 10000, seed: 0}   # arguments of build_report
    overrides:                      # values given to every step of a kind, over its config files
      stage1: {data: {num_workers: 2}, trainer: {max_epochs: 2}}       # gaft fit
      probe: {model: {protocol: {tensorboard: false}}}                 # gaft test (Stage 2)
      supervised: {protocol: {tensorboard: false}}                     # gaft supervised
    slurm:                          # resources of the jobs of ``gaft study --launcher submitit`` (optional)
      partition: gpu                # common values; each step kind may override them
      timeout_min: 240
      stage1: {timeout_min: 720, cpus_per_task: 8, mem_gb: 32}
      probe: {timeout_min: 60}
    methods: [...]                  # the entries, below

``protocol`` holds :class:`~gaft.evaluation.protocol.ProtocolConfig` fields, whose defaults apply to what it
leaves out. ``repetitions``, ``seed`` and ``folds`` reach every evaluation of the study (``model.protocol`` of
a Stage 2 step, ``protocol`` of a supervised one) so that all methods are judged on the same splits and a
step is done when it holds that many repetitions; any other key given here is passed on too.

Each entry of ``methods`` is one method (or one method under an ablation setting)::

    name: gaft_qkv                  # the method name of the summaries and the report (required)
    kind: gaft                      # frozen | gaft | supervised (required)
    id: gaft_qkv-default            # its folder (default: name, or name-group-setting)
    probe: configs/probe/gaft.yaml  # frozen, gaft: the Stage 2 config
    probe_overrides: {...}          # frozen, gaft: values over it
    stage1: [configs/gaft/qkv.yaml, configs/ablations/rank_8.yaml]   # gaft: Stage 1 configs, stacked in order
    stage1_overrides: {...}         # gaft: values over them
    stage1_of: gaft_qkv-default     # gaft, instead of stage1: evaluate the adapters of that entry
    config: configs/baselines/sup_lora_qkv.yaml   # supervised: the baseline's config
    overrides: {...}                # supervised: values over it
    group: rank                     # with setting: a Table 3 row (frozen, gaft)
    setting: "8"
    seeds: [0, 1]                   # default: the study's

``slurm`` holds what each job of a step kind asks for (:mod:`~gaft.pipelines.study.resources`): the common
values, then those of ``stage1``, ``probe`` or ``supervised`` over them, then the defaults
(:data:`SLURM_DEFAULTS`) for what neither gives; ``cluster`` picks submitit's executor (``slurm``, or
``local``: jobs as local processes; default: SLURM where ``srun`` exists). These settings do not bind the
study folder: a rerun may change them.

Overrides are nested mappings of the step's own config keys (``model: {backbone: {img_size: 42}}``); plain
keys merge into ``class_path``/``init_args`` groups as they do on the command line, and a dotted key is a
path (``trainer.max_epochs: 2`` is ``trainer: {max_epochs: 2}``). A step's values are, in this order of
precedence from lowest: what the study sets itself (data root, backbone, output folders, protocol, seed),
the study's ``overrides`` of its kind, the entry's own. Config paths are relative to the working directory.

The keys and their types are the dataclasses of :mod:`~gaft.pipelines.study.spec`, read by jsonargparse as
every command's options are (a wrong type or an unknown key is its refusal, one line naming the file and the
key); this module checks what types cannot say (the keys each kind needs or forbids, entry ids and their
``stage1_of`` references, the protocol's ranges) and resolves the result into a :class:`Study`.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import yaml

from gaft.config_files import resolve_config
from gaft.evaluation.protocol import ProtocolConfig, ProtocolError
from gaft.pipelines.study.resources import SLURM_CLUSTERS, SLURM_DEFAULTS, SLURM_KEYS, slurm_section
from gaft.pipelines.study.spec import (
    KINDS,
    STEP_KINDS,
    Entry,
    ReportSettings,
    StudyError,
    StudyFile,
    read_study_file,
)
from gaft.pipelines.study.values import merge, nest

__all__ = ["KINDS", "RESERVED_IDS", "SHARED_PROTOCOL_KEYS", "SLURM_CLUSTERS", "SLURM_DEFAULTS", "SLURM_KEYS",
           "STEP_KINDS", "Method", "ReportSettings", "Study", "StudyError", "load_study", "merge", "missing_files",
           "nest", "parse_study", "select_methods"]

# the protocol settings every evaluation of a study receives, whether the study file gives them or not
SHARED_PROTOCOL_KEYS = ("repetitions", "seed", "folds")
RESERVED_IDS = ("cache", "logs", "report")

# the keys each kind of entry needs, and those that do not apply to it (given: not None)
_ENTRY_NEEDS = {"frozen": ("probe",), "gaft": ("probe",), "supervised": ("config",)}
_ENTRY_FORBIDS = {
    "frozen": ("stage1", "stage1_of", "stage1_overrides", "config", "overrides"),
    "gaft": ("config", "overrides"),
    "supervised": ("stage1", "stage1_of", "stage1_overrides", "probe", "probe_overrides", "group", "setting"),
}


@dataclass(frozen=True)
class Method:
    """One study entry: a method (or a method under an ablation setting) and the configs that make it.

    ``id`` names its folder (default: ``name``, or ``name-group-setting`` for an ablation); ``name`` is
    the method name written into summaries, so it must be one of the report's (``gaft_qkv`` ...).
    """

    name: str
    kind: str
    id: str
    probe: str | None = None  # Stage 2 config (frozen, gaft)
    probe_overrides: Mapping[str, Any] = field(default_factory=dict)
    stage1: tuple[str, ...] = ()  # Stage 1 configs, stacked in order (gaft)
    stage1_overrides: Mapping[str, Any] = field(default_factory=dict)
    stage1_of: str | None = None  # reuse the Stage 1 adapters of another gaft entry (same configuration)
    config: str | None = None  # baselines config (supervised)
    overrides: Mapping[str, Any] = field(default_factory=dict)
    group: str | None = None  # Table 3 family (beta_kl, rank, prior, pooling)
    setting: str | None = None
    seeds: tuple[int, ...] | None = None  # None: the study's


@dataclass(frozen=True)
class Study:
    """A resolved study file; see the module docstring for what each part becomes."""

    name: str
    out: Path
    traversal: str | None
    hazard: str
    backbone_name: str | None
    backbone_weights: str | None
    seeds: tuple[int, ...]
    protocol: Mapping[str, Any]  # ProtocolConfig fields given to every evaluation (see protocol_values)
    report: ReportSettings
    methods: tuple[Method, ...]
    overrides: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)  # step kind → values
    source: str = "<study>"
    slurm: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)  # step kind → job resources
    cluster: str | None = None  # submitit's executor: slurm | local (None: SLURM where srun exists)

    @property
    def repetitions(self) -> int:
        """What a finished evaluation of this study holds."""
        return int(self.protocol["repetitions"])

    def fixed(self) -> dict[str, Any]:
        """The settings a study folder is bound to: data, backbone and protocol (methods and seeds may grow)."""
        return {
            "data": {"traversal": self.traversal, "hazard": self.hazard},
            "backbone": {"name": self.backbone_name, "weights": self.backbone_weights},
            "protocol": dict(self.protocol),
        }

    def resources(self, kind: str) -> dict[str, Any]:
        """What a job of a step kind (stage1, probe, supervised) asks for: :data:`SLURM_DEFAULTS` under the
        study's ``slurm`` values."""
        return {**SLURM_DEFAULTS, **self.slurm.get(kind, {})}

    def method(self, entry_id: str) -> Method:
        for m in self.methods:
            if m.id == entry_id:
                return m
        raise KeyError(entry_id)


# checks the types cannot make -----------------------------------------------------------------------


def _seeds(value: Any, where: str) -> tuple[int, ...]:
    """A count (0..N-1), a list of distinct non-negative seeds, or the same as text ("3", "0,4")."""
    if isinstance(value, str):
        try:
            value = yaml.safe_load(value) if "," not in value else [int(s) for s in value.split(",")]
        except ValueError as err:
            raise StudyError(f"{where}: expected a count or comma-separated seeds, got {value!r}") from err
    if isinstance(value, int) and not isinstance(value, bool):
        if value < 1:
            raise StudyError(f"{where}: expected at least 1 seed, got {value}")
        return tuple(range(value))
    if isinstance(value, list) and value and all(isinstance(s, int) and not isinstance(s, bool) for s in value):
        if len(set(value)) != len(value) or min(value) < 0:
            raise StudyError(f"{where}: seeds must be distinct non-negative integers, got {value}")
        return tuple(value)
    raise StudyError(f"{where}: expected a number of seeds or a list of seeds, got {value!r}")


def _values(value: dict[str, Any] | None, where: str) -> dict[str, Any]:
    """An overrides mapping: nested config keys of one step, dotted keys expanded."""
    bad = [k for k in value or {} if not k or k.startswith("-")]
    if bad:
        raise StudyError(f"{where}: expected config keys (e.g. trainer: {{max_epochs: 2}}), got {bad[0]!r}")
    return nest(value or {})


def _int(value: Any, where: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise StudyError(f"{where}: expected an integer >= {minimum}, got {value!r}")
    return value


def _protocol(value: dict[str, Any] | None, source: str) -> dict[str, Any]:
    """The study's protocol values, checked by :meth:`ProtocolConfig.coerce`; the shared keys always set."""
    given = nest(value or {})
    defaults = ProtocolConfig()
    minimum = {"repetitions": 1, "seed": 0, "folds": 2}
    shared = {key: _int(given.get(key, getattr(defaults, key)), f"{source}: protocol.{key}", minimum[key])
              for key in SHARED_PROTOCOL_KEYS}
    protocol = {**shared, **{k: v for k, v in given.items() if k not in shared}}
    try:
        ProtocolConfig.coerce(protocol)
    except (ProtocolError, TypeError) as err:
        raise StudyError(f"{source}: protocol: {err}") from err
    return protocol


def _method(entry: Entry, where: str) -> Method:
    """An entry with the keys its kind needs and none it forbids, resolved (config paths, id, overrides)."""
    for key in _ENTRY_NEEDS[entry.kind]:
        if not getattr(entry, key):
            raise StudyError(f"{where}: a {entry.kind} entry needs {key!r}")
    for key in _ENTRY_FORBIDS[entry.kind]:
        if getattr(entry, key) is not None:
            raise StudyError(f"{where}: {key!r} does not apply to a {entry.kind} entry")
    if entry.kind == "gaft" and bool(entry.stage1) == bool(entry.stage1_of):
        raise StudyError(f"{where}: a gaft entry needs either 'stage1' (config files) or 'stage1_of' (an entry id)")
    if (entry.group is None) != (entry.setting is None):
        raise StudyError(f"{where}: 'group' and 'setting' go together (got {entry.group!r}, {entry.setting!r})")
    group = None if entry.group is None else str(entry.group)
    setting = None if entry.setting is None else str(entry.setting)
    entry_id = entry.id or (entry.name if group is None else f"{entry.name}-{group}-{setting}")
    if "/" in entry_id or entry_id.startswith(".") or entry_id in RESERVED_IDS:
        raise StudyError(f"{where}.id: {entry_id!r} cannot name a folder of the study (no '/', not cache/logs/report)")
    stage1 = [entry.stage1] if isinstance(entry.stage1, str) else entry.stage1 or []
    return Method(
        name=entry.name,
        kind=entry.kind,
        id=entry_id,
        probe=None if entry.probe is None else resolve_config(entry.probe),
        probe_overrides=_values(entry.probe_overrides, f"{where}.probe_overrides"),
        stage1=tuple(resolve_config(path) for path in stage1),  # ``configs/...`` also from an installed package
        stage1_overrides=_values(entry.stage1_overrides, f"{where}.stage1_overrides"),
        stage1_of=entry.stage1_of,
        config=None if entry.config is None else resolve_config(entry.config),
        overrides=_values(entry.overrides, f"{where}.overrides"),
        group=group,
        setting=setting,
        seeds=None if entry.seeds is None else _seeds(entry.seeds, f"{where}.seeds"),
    )


def _check_entries(methods: tuple[Method, ...], spec: StudyFile, source: str) -> None:
    """What involves several entries: distinct ids, ``stage1_of`` references, the Stage 1 set of gaft entries."""
    ids = [m.id for m in methods]
    duplicates = sorted({i for i in ids if ids.count(i) > 1})
    if duplicates:
        raise StudyError(f"{source}: entry id(s) {', '.join(duplicates)} appear twice; give each entry its own 'id'")
    by_id = {m.id: m for m in methods}
    for i, m in enumerate(methods):
        if m.stage1_of is not None:
            target = by_id.get(m.stage1_of)
            if target is None or target.kind != "gaft" or target.stage1_of is not None:
                raise StudyError(f"{source}: methods[{i}].stage1_of: {m.stage1_of!r} must be the id of a gaft "
                                 "entry with its own stage1")
    if any(m.kind == "gaft" for m in methods) and not spec.data.traversal:
        raise StudyError(f"{source}: data.traversal (the Stage 1 RGB-D set) is required by gaft entries")


# reading a study ---------------------------------------------------------------------------------------


def parse_study(raw: Any, source: str = "<study>", overrides: Mapping[str, Any] | None = None) -> Study:
    """Check and resolve a study mapping (the content of a study file).

    ``overrides`` are merged over it, nested or by dotted key (``{"data.hazard": DIR}``, ``{"protocol":
    {"repetitions": 3}}``, ``{"seeds": "0,4"}``), as the command line gives them; ``None`` values are ignored.
    """
    spec, entries = read_study_file(raw, source, overrides)
    if not spec.data.hazard:
        raise StudyError(f"{source}: data.hazard (the hazard set folder) is required")
    if not spec.out:
        raise StudyError(f"{source}: 'out' (the study folder) is required")
    methods = tuple(_method(entry, f"{source}: methods[{i}]") for i, entry in enumerate(entries))
    _check_entries(methods, spec, source)
    slurm, cluster = slurm_section(spec.slurm, source)
    step_overrides = spec.overrides or {}
    return Study(
        name=spec.name or Path(source).stem,
        out=Path(spec.out),
        traversal=spec.data.traversal or None,
        hazard=spec.data.hazard,
        backbone_name=spec.backbone.name,
        backbone_weights=spec.backbone.weights,
        seeds=_seeds(spec.seeds, f"{source}: seeds"),
        protocol=_protocol(spec.protocol, source),
        report=spec.report,
        methods=methods,
        overrides={kind: _values(step_overrides.get(kind), f"{source}: overrides.{kind}") for kind in STEP_KINDS},
        source=source,
        slurm=slurm,
        cluster=cluster,
    )


def load_study(path: str | os.PathLike, overrides: Mapping[str, Any] | None = None) -> Study:
    """Read and check a study file (see :func:`parse_study` for ``overrides``)."""
    path = Path(path)
    if not path.is_file():
        raise StudyError(f"{path}: no such study file")
    try:
        raw = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" (line {mark.line + 1})" if mark is not None else ""
        raise StudyError(f"{path}: not valid YAML{where}: {err}") from err
    return parse_study(raw, str(path), overrides)


def missing_files(study: Study) -> list[str]:
    """``"methods[i].key: PATH"`` for every config file of the study that does not exist."""
    missing = []
    for i, m in enumerate(study.methods):
        for key, paths in (("probe", [m.probe]), ("stage1", m.stage1), ("config", [m.config])):
            missing += [f"methods[{i}].{key}: {p}" for p in paths if p is not None and not Path(p).is_file()]
    return missing


def select_methods(study: Study, ids: Sequence[str]) -> Study:
    """The study restricted to the entries ``ids`` (plus the entries their ``stage1_of`` needs)."""
    known = [m.id for m in study.methods]
    unknown = [i for i in ids if i not in known]
    if unknown:
        raise StudyError(f"{study.source}: unknown entry id(s) {', '.join(unknown)}; entries: {', '.join(known)}")
    wanted = set(ids) | {m.stage1_of for m in study.methods if m.id in ids and m.stage1_of}
    return replace(study, methods=tuple(m for m in study.methods if m.id in wanted))
