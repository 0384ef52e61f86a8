"""Studies (SPEC §11): methods × seeds × protocol settings, run as resumable steps, then the report.

A study file (``configs/study/*.yaml``) lists methods, each a kind of run built from existing config
files: ``frozen`` (one Stage 2 evaluation, no seeds), ``gaft`` (per seed: a Stage 1 fit, then Stage 2
on its adapter) and ``supervised`` (per seed: ``gaft supervised``). :func:`plan_study` turns it into
:class:`Step` s with fixed output paths, so whether a step is finished is a file check
(:func:`step_state`), and :func:`run_study` runs what is missing, then :func:`gaft.evaluation.report.build_report`.

Each step runs in a child process (forked from a fork server once Lightning is imported, on
Linux; a fresh ``python -m gaft`` elsewhere): Lightning, seeds, thread settings and warning filters of
one step cannot leak into the next, memory is returned after every fit, and an interrupted step leaves
only what its own atomic writes left, which is what resuming relies on. Forking saves the seconds an
interpreter needs to import Lightning, per step.

Layout of the study folder ``OUT``::

    OUT/study.json                     the resolved study (a rerun with other data/backbone/protocol is refused)
    OUT/<entry>/loso/                  frozen: Stage 2 (results.csv, summary.json)
    OUT/<entry>/run<seed>/stage1/      gaft: Stage 1 (TensorBoard, config.yaml, checkpoints/, done.json)
    OUT/<entry>/run<seed>/loso/        gaft: Stage 2
    OUT/<entry>/run<seed>/             supervised: results.csv, summary.json
    OUT/cache/features/                feature cache shared by every Stage 2 step
    OUT/logs/<step>.log                output of each step (unless run verbose)
    OUT/study_log.jsonl                one line per step and attempt: ran / resumed / skipped / failed, seconds
    OUT/report/                        Tables 1-3, paired ΔF2, Figure 2 of every finished evaluation
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import yaml

from gaft.io import write_json

KINDS = ("frozen", "gaft", "supervised")
STEP_KINDS = ("stage1", "probe", "supervised")
ADAPTER_FILE = "checkpoints/best.adapter.safetensors"
LAST_CHECKPOINT = "checkpoints/last.ckpt"
STAGE1_DONE = "done.json"
LOG_FILE = "study_log.jsonl"
STUDY_FILE = "study.json"
# what must agree between a study folder and a rerun into it; methods and seeds may grow
FIXED_KEYS = ("data", "backbone", "protocol")

_TOP_KEYS = {"name", "out", "data", "backbone", "seeds", "protocol", "report", "args", "methods"}
_ENTRY_KEYS = {"name", "id", "kind", "stage1", "stage1_of", "stage1_args", "probe", "probe_args", "config", "args",
               "group", "setting", "seeds"}
_ENTRY_NEEDS = {"frozen": ("probe",), "gaft": ("probe",), "supervised": ("config",)}
_ENTRY_FORBIDS = {
    "frozen": ("stage1", "stage1_of", "stage1_args", "config", "args"),
    "gaft": ("config", "args"),
    "supervised": ("stage1", "stage1_of", "stage1_args", "probe", "probe_args", "group", "setting"),
}


class StudyError(ValueError):
    """A study file is malformed, or a study folder holds a study with other settings."""


# the study file ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Protocol:
    """The repeated-LOSO settings every Stage 2 evaluation of the study shares (SPEC §9)."""

    repetitions: int = 50
    seed: int = 0
    folds: int = 5


@dataclass(frozen=True)
class ReportSettings:
    """Arguments of :func:`gaft.evaluation.report.build_report`."""

    reference: str = "gaft_qkv_mlp"
    draws: int = 10_000
    seed: int = 0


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
    probe_args: tuple[str, ...] = ()
    stage1: tuple[str, ...] = ()  # Stage 1 configs, stacked in order (gaft)
    stage1_args: tuple[str, ...] = ()
    stage1_of: str | None = None  # reuse the Stage 1 adapters of another gaft entry (same configuration)
    config: str | None = None  # baselines config (supervised)
    args: tuple[str, ...] = ()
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
    protocol: Protocol
    report: ReportSettings
    methods: tuple[Method, ...]
    args: Mapping[str, tuple[str, ...]] = field(default_factory=dict)  # step kind → arguments of every such step
    source: str = "<study>"

    def fixed(self) -> dict[str, Any]:
        """The settings a study folder is bound to (see :data:`FIXED_KEYS`)."""
        return {
            "data": {"traversal": self.traversal, "hazard": self.hazard},
            "backbone": {"name": self.backbone_name, "weights": self.backbone_weights},
            "protocol": asdict(self.protocol),
        }

    def method(self, entry_id: str) -> Method:
        for m in self.methods:
            if m.id == entry_id:
                return m
        raise KeyError(entry_id)


def _seeds(value: Any, where: str) -> tuple[int, ...]:
    if isinstance(value, bool):
        raise StudyError(f"{where}: expected a number of seeds or a list of seeds, got {value!r}")
    if isinstance(value, int):
        if value < 1:
            raise StudyError(f"{where}: expected at least 1 seed, got {value}")
        return tuple(range(value))
    if isinstance(value, str):
        try:
            return _seeds(yaml.safe_load(value) if "," not in value else [int(s) for s in value.split(",")], where)
        except ValueError as err:
            raise StudyError(f"{where}: expected a count or comma-separated seeds, got {value!r}") from err
    if isinstance(value, list) and value and all(isinstance(s, int) and not isinstance(s, bool) for s in value):
        if len(set(value)) != len(value) or min(value) < 0:
            raise StudyError(f"{where}: seeds must be distinct non-negative integers, got {value}")
        return tuple(value)
    raise StudyError(f"{where}: expected a number of seeds or a list of seeds, got {value!r}")


def _strings(value: Any, where: str) -> tuple[str, ...]:
    if value is None:
        return ()
    if isinstance(value, str):
        return (value,)
    if not isinstance(value, list):
        raise StudyError(f"{where}: expected a list, got {type(value).__name__}")
    bad = [v for v in value if isinstance(v, dict | list) or v is None]
    if bad:
        raise StudyError(f"{where}: expected plain values (command-line arguments), got {bad[0]!r}")
    # YAML reads `- 0.001` as a float and `- true` as a bool; the command line wants their text
    return tuple(("true" if v else "false") if isinstance(v, bool) else str(v) for v in value)


def _mapping(value: Any, where: str, known: set[str]) -> dict[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise StudyError(f"{where}: expected a mapping, got {type(value).__name__}")
    unknown = sorted(set(value) - known)
    if unknown:
        raise StudyError(f"{where}: unknown key(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    return value


def _int(value: Any, where: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise StudyError(f"{where}: expected an integer >= {minimum}, got {value!r}")
    return value


def _entry_id(name: str, group: str | None, setting: str | None) -> str:
    return name if group is None else f"{name}-{group}-{setting}"


def _method(raw: Any, where: str) -> Method:
    if not isinstance(raw, dict):
        raise StudyError(f"{where}: expected a mapping with name and kind, got {raw!r}")
    _mapping(raw, where, _ENTRY_KEYS)
    name, kind = raw.get("name"), raw.get("kind")
    if not isinstance(name, str) or not name:
        raise StudyError(f"{where}.name: expected the method name (e.g. gaft_qkv), got {name!r}")
    if kind not in KINDS:
        raise StudyError(f"{where}.kind: expected one of {', '.join(KINDS)}, got {kind!r}")
    for key in _ENTRY_NEEDS[kind]:
        if not raw.get(key):
            raise StudyError(f"{where}: a {kind} entry needs {key!r}")
    for key in _ENTRY_FORBIDS[kind]:
        if key in raw:
            raise StudyError(f"{where}: {key!r} does not apply to a {kind} entry")
    if kind == "gaft" and bool(raw.get("stage1")) == bool(raw.get("stage1_of")):
        raise StudyError(f"{where}: a gaft entry needs either 'stage1' (config files) or 'stage1_of' (an entry id)")
    group, setting = raw.get("group"), raw.get("setting")
    if (group is None) != (setting is None):
        raise StudyError(f"{where}: 'group' and 'setting' go together (got {group!r}, {setting!r})")
    group = None if group is None else str(group)
    setting = None if setting is None else str(setting)
    entry_id = str(raw.get("id") or _entry_id(name, group, setting))
    if "/" in entry_id or entry_id.startswith(".") or entry_id in ("cache", "logs", "report"):
        raise StudyError(f"{where}.id: {entry_id!r} cannot name a folder of the study (no '/', not cache/logs/report)")
    return Method(
        name=name,
        kind=kind,
        id=entry_id,
        probe=raw.get("probe"),
        probe_args=_strings(raw.get("probe_args"), f"{where}.probe_args"),
        stage1=_strings(raw.get("stage1"), f"{where}.stage1"),
        stage1_args=_strings(raw.get("stage1_args"), f"{where}.stage1_args"),
        stage1_of=raw.get("stage1_of"),
        config=raw.get("config"),
        args=_strings(raw.get("args"), f"{where}.args"),
        group=group,
        setting=setting,
        seeds=None if raw.get("seeds") is None else _seeds(raw["seeds"], f"{where}.seeds"),
    )


def parse_study(raw: Any, source: str = "<study>", overrides: Mapping[str, Any] | None = None) -> Study:
    """Check and resolve a study mapping (the content of a study file).

    ``overrides`` replace values by dotted key (``data.hazard``, ``backbone.weights``, ``seeds``,
    ``protocol.repetitions``, ``out``), as the command line gives them.
    """
    if not isinstance(raw, dict):
        raise StudyError(f"{source}: expected a mapping at the top level")
    raw = json.loads(json.dumps(raw))  # a deep copy that overrides may change
    for dotted, value in (overrides or {}).items():
        if value is None:
            continue
        node = raw
        *parents, leaf = dotted.split(".")
        for part in parents:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise StudyError(f"{source}: cannot override {dotted}: {part} is not a mapping")
        node[leaf] = value
    _mapping(raw, source, _TOP_KEYS)
    data = _mapping(raw.get("data"), f"{source}: data", {"traversal", "hazard"})
    backbone = _mapping(raw.get("backbone"), f"{source}: backbone", {"name", "weights"})
    protocol = _mapping(raw.get("protocol"), f"{source}: protocol", set(Protocol.__dataclass_fields__))
    report = _mapping(raw.get("report"), f"{source}: report", set(ReportSettings.__dataclass_fields__))
    step_args = _mapping(raw.get("args"), f"{source}: args", set(STEP_KINDS))
    if not data.get("hazard"):
        raise StudyError(f"{source}: data.hazard (the hazard set folder) is required")
    if "out" not in raw or not raw["out"]:
        raise StudyError(f"{source}: 'out' (the study folder) is required")
    raw_methods = raw.get("methods")
    if not isinstance(raw_methods, list) or not raw_methods:
        raise StudyError(f"{source}: 'methods' must be a non-empty list of entries")
    methods = tuple(_method(m, f"{source}: methods[{i}]") for i, m in enumerate(raw_methods))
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
    if any(m.kind == "gaft" for m in methods) and not data.get("traversal"):
        raise StudyError(f"{source}: data.traversal (the Stage 1 RGB-D set) is required by gaft entries")
    proto = Protocol(
        repetitions=_int(protocol.get("repetitions", Protocol.repetitions), f"{source}: protocol.repetitions", 1),
        seed=_int(protocol.get("seed", Protocol.seed), f"{source}: protocol.seed", 0),
        folds=_int(protocol.get("folds", Protocol.folds), f"{source}: protocol.folds", 2),
    )
    rep = ReportSettings(
        reference=str(report.get("reference", ReportSettings.reference)),
        draws=_int(report.get("draws", ReportSettings.draws), f"{source}: report.draws", 1),
        seed=_int(report.get("seed", ReportSettings.seed), f"{source}: report.seed", 0),
    )
    return Study(
        name=str(raw.get("name") or Path(source).stem),
        out=Path(raw["out"]),
        traversal=None if not data.get("traversal") else str(data["traversal"]),
        hazard=str(data["hazard"]),
        backbone_name=backbone.get("name"),
        backbone_weights=None if backbone.get("weights") is None else str(backbone["weights"]),
        seeds=_seeds(raw.get("seeds", 1), f"{source}: seeds"),
        protocol=proto,
        report=rep,
        methods=methods,
        args={kind: _strings(step_args.get(kind), f"{source}: args.{kind}") for kind in STEP_KINDS},
        source=source,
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


# planning (pure: no file is read) ---------------------------------------------------------------


@dataclass(frozen=True)
class Step:
    """One command of a study: where it writes and the ``gaft`` arguments that make it."""

    id: str  # "gaft_qkv/run0/stage1"
    kind: str  # stage1 | probe | supervised
    method: Method
    seed: int | None
    out: Path  # the folder the step writes: Stage 1 log dir, or a run directory with results.csv
    argv: tuple[str, ...]  # gaft command line, without the resume argument a half-done fit gets
    repetitions: int  # what a finished evaluation holds (unused by Stage 1)
    adapter: Path | None = None  # Stage 1: the adapter it produces; probe of gaft: the adapter it reads

    @property
    def title(self) -> str:
        what = {"stage1": "Stage 1 fit", "probe": "Stage 2 LOSO", "supervised": "supervised baseline + LOSO"}
        run = "" if self.seed is None else f" run {self.seed}"
        return f"{self.method.id}{run}: {what[self.kind]}"


def _backbone_args(study: Study, prefix: str) -> list[str]:
    args = []
    if study.backbone_name is not None:
        args += [f"{prefix}.name", study.backbone_name]
    if study.backbone_weights is not None:
        args += [f"{prefix}.weights", study.backbone_weights]
    return args


def _stage1_dir(study: Study, entry_id: str, seed: int) -> Path:
    return study.out / entry_id / f"run{seed}" / "stage1"


def _probe_step(study: Study, m: Method, seed: int | None, adapter: Path | None) -> Step:
    base = study.out / m.id if seed is None else study.out / m.id / f"run{seed}"
    out = base / "loso"
    p = study.protocol
    argv = ["test", "--config", str(m.probe), "--data.root", study.hazard, *_backbone_args(study, "--model.backbone"),
            "--model.method", m.name, "--model.out_dir", str(out), "--model.cache_dir", str(study.out / "cache" /
            "features"), "--trainer.default_root_dir", str(out), "--model.protocol.repetitions", str(p.repetitions),
            "--model.protocol.seed", str(p.seed), "--model.protocol.folds", str(p.folds)]  # fmt: skip
    if seed is not None:
        argv += ["--model.run", str(seed)]
    if adapter is not None:
        argv += ["--model.adapter", str(adapter)]
    if m.group is not None:
        argv += ["--model.group", m.group, "--model.setting", str(m.setting)]  # a Table 3 row
    argv += [*study.args.get("probe", ()), *m.probe_args]
    step_id = f"{m.id}/loso" if seed is None else f"{m.id}/run{seed}/loso"
    return Step(step_id, "probe", m, seed, out, tuple(argv), p.repetitions, adapter)


def _stage1_step(study: Study, m: Method, seed: int) -> Step:
    log_dir = _stage1_dir(study, m.id, seed)
    argv = ["fit"]
    for config in m.stage1:
        argv += ["--config", config]
    argv += ["--data.root", str(study.traversal), *_backbone_args(study, "--model.backbone"),
             "--seed_everything", str(seed),
             # TensorBoardLogger writes to save_dir/name/version: OUT/<entry>/run<seed>/stage1
             "--trainer.logger.init_args.save_dir", str(study.out / m.id),
             "--trainer.logger.init_args.name", f"run{seed}", "--trainer.logger.init_args.version", "stage1",
             *study.args.get("stage1", ()), *m.stage1_args]  # fmt: skip
    return Step(f"{m.id}/run{seed}/stage1", "stage1", m, seed, log_dir, tuple(argv), 0, log_dir / ADAPTER_FILE)


def _supervised_step(study: Study, m: Method, seed: int) -> Step:
    out = study.out / m.id / f"run{seed}"
    p = study.protocol
    argv = ["supervised", "--config", str(m.config), "--method", m.name, "--seed", str(seed), "--out_dir", str(out),
            "--data.root", study.hazard, *_backbone_args(study, "--backbone"),
            "--cache_dir", str(study.out / "cache" / "features"), "--protocol.repetitions", str(p.repetitions),
            "--protocol.seed", str(p.seed), "--protocol.folds", str(p.folds),
            *study.args.get("supervised", ()), *m.args]  # fmt: skip
    return Step(f"{m.id}/run{seed}", "supervised", m, seed, out, tuple(argv), study.protocol.repetitions)


def plan_study(study: Study) -> list[Step]:
    """Every step of the study, in the order they run.

    Frozen evaluations come first (no seeds), then seed by seed every seeded entry in file order
    (Stage 1 before its Stage 2), so an interrupted study holds whole seeds that a report can use.
    """
    steps = [_probe_step(study, m, None, None) for m in study.methods if m.kind == "frozen"]
    seeded = [m for m in study.methods if m.kind != "frozen"]
    seeds = sorted({s for m in seeded for s in (m.seeds or study.seeds)}, key=lambda s: (s not in study.seeds, s))
    for seed in seeds:
        for m in seeded:
            if seed not in (m.seeds or study.seeds):
                continue
            if m.kind == "supervised":
                steps.append(_supervised_step(study, m, seed))
            elif m.stage1_of is None:
                stage1 = _stage1_step(study, m, seed)
                steps += [stage1, _probe_step(study, m, seed, stage1.adapter)]
            else:
                adapter = _stage1_dir(study, m.stage1_of, seed) / ADAPTER_FILE
                steps.append(_probe_step(study, m, seed, adapter))
    missing = [(m.id, s) for m in study.methods if m.stage1_of
               for s in (m.seeds or study.seeds) if s not in (study.method(m.stage1_of).seeds or study.seeds)]
    if missing:
        entry, seed = missing[0]
        raise StudyError(f"{study.source}: {entry} reuses the Stage 1 of {study.method(entry).stage1_of}, which has "
                         f"no seed {seed}")
    return steps


# state (file checks) ----------------------------------------------------------------------------

DONE, PARTIAL, TODO = "done", "partial", "todo"


def _summary(out: Path) -> dict[str, Any] | None:
    try:
        summary = json.loads((out / "summary.json").read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return summary if isinstance(summary, dict) else None


def step_state(step: Step) -> str:
    """``done``, ``partial`` (a rerun resumes it) or ``todo``, from the files the step writes.

    Stage 1 is done when the study recorded the fit's end (``done.json``) and its adapter exists;
    it is partial when Lightning's ``last.ckpt`` exists. An evaluation is done when its summary holds
    all the study's repetitions, partial when results.csv has rows.
    """
    if step.kind == "stage1":
        if (step.out / STAGE1_DONE).is_file() and step.adapter is not None and step.adapter.is_file():
            return DONE
        return PARTIAL if (step.out / LAST_CHECKPOINT).is_file() else TODO
    summary = _summary(step.out)
    if summary is not None and summary.get("repetitions_done") == step.repetitions \
            and (summary.get("protocol") or {}).get("repetitions") == step.repetitions:
        return DONE
    return PARTIAL if (step.out / "results.csv").is_file() else TODO


def step_command(step: Step) -> list[str]:
    """The ``gaft`` arguments to run now: a half-done fit resumes from its last checkpoint."""
    argv = list(step.argv)
    if step.kind == "stage1" and (step.out / LAST_CHECKPOINT).is_file():
        # "last": the Trainer finds OUT/<entry>/run<seed>/stage1/checkpoints/last.ckpt through the fixed logger
        # path. A file path would make LightningCLI re-read the module's hyperparameters from the checkpoint as
        # config values, which Stage 1's recorded hyperparameters are not.
        argv += ["--ckpt_path", "last"]
    return argv


# execution ----------------------------------------------------------------------------------------

Runner = Callable[[Sequence[str], Path | None], int]


def run_gaft(argv: Sequence[str], log: Path | None) -> int:
    """Run ``gaft ARGV`` in a child process; its output goes to ``log`` (or this terminal). Returns its exit status.

    On Linux the child is forked from a fork server that imported the heavy modules once (Lightning alone
    takes seconds to import, per step); elsewhere it is a fresh ``python -m gaft``.
    """
    if log is not None:
        log.parent.mkdir(parents=True, exist_ok=True)
        with open(log, "ab") as handle:
            handle.write(f"$ gaft {' '.join(argv)}\n".encode())
    if sys.platform.startswith("linux"):
        return _run_forked(list(argv), log)
    command = [sys.executable, "-m", "gaft", *argv]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    if log is None:
        return subprocess.call(command, env=env)
    with open(log, "ab") as handle:
        return subprocess.call(command, env=env, stdout=handle, stderr=subprocess.STDOUT)


# Imported once by the fork server, so every step starts with them loaded. The server itself never runs
# torch, so its children inherit no thread pools (forking a process whose OpenMP pool has run deadlocks).
PRELOAD = ("lightning.pytorch", "lightning.pytorch.cli", "gaft.cli", "gaft.pipelines.lightning",
           "gaft.pipelines.hazard",
           "gaft.modules.stage1")


def _child(argv: list[str], log: str | None) -> None:
    import multiprocessing

    # a fork-server child inherits "forkserver" as its start method; its own data-loader workers should fork
    # from it as usual (a new fork server would import the whole stack again for every loader)
    multiprocessing.set_start_method("fork", force=True)
    if log is not None:
        fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_APPEND)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        os.close(fd)
        # the inherited sys.stdout may not write to fd 1 (a test runner's capture): bind both to the log
        sys.stdout = open(1, "w", buffering=1, closefd=False)  # noqa: SIM115
        sys.stderr = open(2, "w", buffering=1, closefd=False)  # noqa: SIM115
    sys.argv = ["gaft", *argv]  # LightningCLI compares its args with sys.argv
    from gaft.cli import main

    try:
        code = main(argv)
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
    sys.exit(code)


def _run_forked(argv: list[str], log: Path | None) -> int:
    import multiprocessing

    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(list(PRELOAD))
    process = context.Process(target=_child, args=(argv, None if log is None else str(log)))
    process.start()
    try:
        process.join()
    except KeyboardInterrupt:
        # the child got the same SIGINT and is closing its files; give it a moment, then stop it
        process.join(timeout=10)
        if process.is_alive():
            process.terminate()
            process.join()
        raise
    return int(process.exitcode if process.exitcode is not None else 1)


@dataclass
class StepRecord:
    """What happened to one step in one call of :func:`run_study`."""

    step: str
    status: str  # ran | resumed | skipped | failed | not run
    seconds: float = 0.0
    returncode: int | None = None


@dataclass
class StudyOutcome:
    """Result of :func:`run_study`."""

    records: list[StepRecord]
    report: dict[str, Any] | None  # build_report's result, None when no report was built
    complete: bool  # every step is done
    failed: StepRecord | None = None
    seconds: float = 0.0

    @property
    def report_dir(self) -> Path | None:
        return None if self.report is None else Path(self.report["out_dir"])


def _check_folder(study: Study) -> None:
    """Bind the study folder to its data, backbone and protocol, so that runs of different studies never mix."""
    file = study.out / STUDY_FILE
    record = {"name": study.name, "source": study.source, **study.fixed()}
    if file.is_file():
        try:
            previous = json.loads(file.read_text())
        except json.JSONDecodeError as err:
            raise StudyError(f"{file}: not valid JSON (line {err.lineno}); remove it or use another 'out'") from err
        differing = [k for k in FIXED_KEYS if previous.get(k) != record[k]]
        if differing:
            details = "; ".join(f"{k}: recorded {previous.get(k)}, requested {record[k]}" for k in differing)
            raise StudyError(f"{study.out} holds a study with other settings ({details}); use another 'out' "
                             "(--out DIR) or the same settings")
    record.update(methods=[asdict(m) for m in study.methods], seeds=list(study.seeds))
    if not file.is_file() or json.loads(file.read_text()) != json.loads(json.dumps(record)):
        write_json(file, record)  # rewritten only on change: its time tells whether the report is current


def _append_log(study: Study, record: StepRecord) -> None:
    with open(study.out / LOG_FILE, "a") as handle:
        handle.write(json.dumps({**asdict(record), "time": time.strftime("%Y-%m-%dT%H:%M:%S")}) + "\n")


def read_log(out: str | os.PathLike) -> list[dict[str, Any]]:
    """The records of ``OUT/study_log.jsonl``, oldest first."""
    file = Path(out) / LOG_FILE
    return [json.loads(line) for line in file.read_text().splitlines() if line.strip()] if file.is_file() else []


def _duration(seconds: float) -> str:
    minutes, sec = divmod(int(round(seconds)), 60)
    return f"{minutes}m{sec:02d}s" if minutes else f"{seconds:.1f}s"


def _report_is_current(study: Study, run_dirs: Sequence[Path]) -> bool:
    report = study.out / "report" / "report.json"
    if not report.is_file():
        return False
    newest = max([(d / "summary.json").stat().st_mtime for d in run_dirs] + [(study.out / STUDY_FILE).stat().st_mtime])
    return report.stat().st_mtime >= newest


def run_study(
    study: Study,
    *,
    max_steps: int | None = None,
    runner: Runner | None = None,
    verbose: bool = False,
    report: bool = True,
    console=None,
) -> StudyOutcome:
    """Run every step of ``study`` that is not done, then build the report.

    Args:
        study: from :func:`load_study`.
        max_steps: stop after running this many steps (skipped ones do not count); the study is then
            incomplete and a later call resumes it.
        runner: ``runner(argv, log) -> exit status`` (default :func:`run_gaft`, a child process).
        verbose: step output on this terminal instead of ``OUT/logs/<step>.log``.
        report: build the report when every step is done.
        console: a ``rich.console.Console`` (default: a new one on stdout).
    """
    from rich.console import Console

    console = console or Console()
    runner = runner or run_gaft
    start = time.perf_counter()
    steps = plan_study(study)
    missing = missing_files(study)
    if missing:
        raise StudyError(f"{study.source}: config file(s) not found (paths are relative to the working directory): "
                         + "; ".join(missing))
    study.out.mkdir(parents=True, exist_ok=True)
    _check_folder(study)
    states = [step_state(s) for s in steps]
    todo = sum(s != DONE for s in states)
    console.print(f"[bold]study {study.name}[/]: {len(steps)} steps, {len(steps) - todo} done, {todo} to run "
                  f"→ {study.out}")
    records: list[StepRecord] = []
    executed = 0
    failed = None
    for k, (step, state) in enumerate(zip(steps, states, strict=True), start=1):
        # recomputed: a step may have been finished by its Stage 1 twin meanwhile
        remaining = sum(step_state(s) != DONE for s in steps[k:])
        head = f"[{k}/{len(steps)}] {step.title}"
        if state == DONE:
            records.append(StepRecord(step.id, "skipped"))
            _append_log(study, records[-1])
            console.print(f"{head}: done, skipped ({remaining} remaining)")
            continue
        if max_steps is not None and executed >= max_steps:
            records += [StepRecord(s.id, "not run") for s in steps[k - 1:] if step_state(s) != DONE]
            console.print(f"stopped after {executed} step(s) as asked; {remaining + 1} remaining. Rerun to resume.")
            break
        if step.kind == "probe" and step.adapter is not None and not step.adapter.is_file():
            failed = StepRecord(step.id, "failed")
            console.print(f"[red]{head}: its adapter {step.adapter} does not exist[/] (its Stage 1 did not finish)")
            break
        resuming = state == PARTIAL
        console.print(f"{head}: {'resuming' if resuming else 'running'} ({remaining} more after it, "
                      f"{_duration(time.perf_counter() - start)} so far)")
        log = None if verbose else study.out / "logs" / (step.id.replace("/", "_") + ".log")
        t0 = time.perf_counter()
        try:
            code = runner(step_command(step), log)
        except KeyboardInterrupt:
            records.append(StepRecord(step.id, "failed", time.perf_counter() - t0, 130))
            _append_log(study, records[-1])
            console.print(f"[yellow]interrupted during {step.id}; rerun the same command to resume[/]")
            raise
        seconds = time.perf_counter() - t0
        executed += 1
        if code == 0 and step.kind == "stage1":
            if step.adapter is None or not step.adapter.is_file():
                code = -1
            else:
                write_json(step.out / STAGE1_DONE, {"argv": list(step_command(step)), "seconds": round(seconds, 2),
                                                     "adapter": str(step.adapter)})
        if code == 0 and step.kind != "stage1" and step_state(step) != DONE:
            summary = _summary(step.out) or {}
            got = (summary.get("protocol") or {}).get("repetitions")
            console.print(f"[red]{step.id} finished but its summary holds {summary.get('repetitions_done')} of "
                          f"{got} repetitions, not the study's {step.repetitions}[/]: the config must take the "
                          "study's protocol settings")
            code = -1
        record = StepRecord(step.id, ("resumed" if resuming else "ran") if code == 0 else "failed", seconds, code)
        records.append(record)
        _append_log(study, record)
        if code != 0:
            failed = record
            console.print(f"[red]{head}: failed (exit status {code}) after {_duration(seconds)}[/]")
            if log is not None and log.is_file():
                tail = log.read_text(errors="replace").splitlines()[-25:]
                console.print("\n".join(tail), markup=False, highlight=False)
                console.print(f"full output: {log}")
            break
        console.print(f"{head}: finished in {_duration(seconds)}")

    complete = failed is None and all(step_state(s) == DONE for s in steps)
    result = None
    if complete and report:
        result = _report(study, steps, console)
    outcome = StudyOutcome(records, result, complete, failed, time.perf_counter() - start)
    _print_table(console, outcome)
    return outcome


def _report(study: Study, steps: Sequence[Step], console) -> dict[str, Any]:
    from gaft.evaluation.report import build_report

    run_dirs = [s.out for s in steps if s.kind != "stage1"]
    out = study.out / "report"
    if _report_is_current(study, run_dirs):
        console.print(f"report: up to date, skipped → {out}")
        result = json.loads((out / "report.json").read_text())
    else:
        console.print(f"report of {len(run_dirs)} evaluations ({study.report.draws} bootstrap draws) ...")
        result = build_report(run_dirs, out, reference=study.report.reference, draws=study.report.draws,
                              seed=study.report.seed, progress=console.is_terminal)
    for note in result.get("notes", []):
        console.print(f"note: {note}", markup=False, highlight=False)
    return {**result, "out_dir": str(out)}


def _print_table(console, outcome: StudyOutcome) -> None:
    from rich.table import Table

    table = Table(title="study steps", show_lines=False)
    for column in ("step", "status", "time"):
        table.add_column(column, justify="right" if column == "time" else "left")
    for r in outcome.records:
        table.add_row(r.step, r.status, _duration(r.seconds) if r.seconds else "—")
    console.print(table)
    ran = sum(r.status in ("ran", "resumed") for r in outcome.records)
    skipped = sum(r.status == "skipped" for r in outcome.records)
    state = "complete" if outcome.complete else ("failed" if outcome.failed else "incomplete")
    console.print(f"study {state}: {ran} ran, {skipped} skipped, {_duration(outcome.seconds)}")
    if outcome.report_dir is not None:
        console.print(f"report: {outcome.report_dir / 'report.md'} (figure: {outcome.report_dir / 'figure2.png'})")


def describe_plan(study: Study) -> list[tuple[str, str, str]]:
    """(step id, state, command line) of every step, for ``gaft study --dry-run``."""
    return [(s.id, step_state(s), "gaft " + " ".join(step_command(s))) for s in plan_study(study)]
