"""Planning (pure: no file is read): a study becomes its steps, each a command, config files and values.

Every step writes to a fixed folder of the study (``OUT/<entry>/run<seed>/{stage1,loso}``), so whether it
is finished is a file check (:mod:`gaft.pipelines.study.state`) and a rerun finds its partial output.

The steps form a dependency graph (:attr:`Step.after`): a Stage 2 step of a GAFT entry needs the adapter of
its Stage 1 fit (its own, or that of the entry its ``stage1_of`` names); frozen and supervised steps need
nothing. A launcher may run any steps whose ``after`` are done at the same time.
"""

from __future__ import annotations

import json
import shlex
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gaft.pipelines.study.schema import Method, Study, StudyError, merge

ADAPTER_FILE = "checkpoints/best.adapter.safetensors"
COMMANDS = {"stage1": "fit", "probe": "test", "supervised": "supervised"}  # step kind → gaft command


def config_argv(configs: Sequence[str | Path], values: Mapping[str, Any]) -> list[str]:
    """A step's command arguments: each config file, then the values as one more config (JSON text).

    The one place a study turns a step into arguments: the log's command line and the child's call use it.
    """
    argv: list[str] = []
    for config in configs:
        argv += ["--config", str(config)]
    return [*argv, "--config", json.dumps(values)]


@dataclass(frozen=True, eq=False)
class Step:
    """One run of a study: ``gaft COMMAND --config CONFIG... --config VALUES`` and where it writes.

    ``values`` is a nested mapping of the command's config keys that overrides the config files (stacked
    in order), e.g. ``{"data": {"root": DIR}, "model": {"protocol": {"repetitions": 10}}, "seed_everything": 3}``.
    """

    id: str  # "gaft_qkv/run0/stage1"
    kind: str  # stage1 | probe | supervised
    method: Method
    seed: int | None
    out: Path  # the folder the step writes: Stage 1 log dir, or a run directory with results.csv
    configs: tuple[str, ...]
    values: Mapping[str, Any]  # without the resume value a half-done fit gets
    repetitions: int  # what a finished evaluation holds (unused by Stage 1)
    adapter: Path | None = None  # Stage 1: the adapter it produces; probe of gaft: the adapter it reads
    after: tuple[str, ...] = ()  # ids of the steps that must be done first (a probe: the Stage 1 of its adapter)

    @property
    def command(self) -> str:
        """The gaft command: ``fit`` (Stage 1), ``test`` (Stage 2) or ``supervised``."""
        return COMMANDS[self.kind]

    @property
    def title(self) -> str:
        what = {"stage1": "Stage 1 fit", "probe": "Stage 2 LOSO", "supervised": "supervised baseline + LOSO"}
        run = "" if self.seed is None else f" run {self.seed}"
        return f"{self.method.id}{run}: {what[self.kind]}"

    def argv(self) -> list[str]:
        """The command's arguments (:func:`config_argv` of the step's configs and values)."""
        return config_argv(self.configs, self.values)

    def command_line(self) -> str:
        """The equivalent shell command (what the step's log starts with)."""
        return shlex.join(["gaft", self.command, *self.argv()])


def _backbone(study: Study) -> dict[str, Any]:
    """``{"backbone": {name, weights}}`` with what the study sets (unset: the configs' own), or nothing."""
    backbone = {k: v for k, v in (("name", study.backbone_name), ("weights", study.backbone_weights)) if v is not None}
    return {"backbone": backbone} if backbone else {}


def _cache_dir(study: Study) -> str:
    return str(study.out / "cache" / "features")  # shared by every Stage 2 step


def _stage1_dir(study: Study, entry_id: str, seed: int) -> Path:
    return study.out / entry_id / f"run{seed}" / "stage1"


def _probe_step(study: Study, m: Method, seed: int | None, adapter: Path | None, after: tuple[str, ...] = ()) -> Step:
    base = study.out / m.id if seed is None else study.out / m.id / f"run{seed}"
    out = base / "loso"
    model: dict[str, Any] = {**_backbone(study), "method": m.name, "out_dir": str(out),
                             "cache_dir": _cache_dir(study), "protocol": dict(study.protocol)}
    if seed is not None:
        model["run"] = seed
    if adapter is not None:
        model["adapter"] = str(adapter)
    if m.group is not None:
        model.update(group=m.group, setting=m.setting)  # a Table 3 row
    own = {"data": {"root": study.hazard}, "model": model, "trainer": {"default_root_dir": str(out)}}
    values = merge(own, study.overrides.get("probe", {}), m.probe_overrides)
    step_id = f"{m.id}/loso" if seed is None else f"{m.id}/run{seed}/loso"
    return Step(step_id, "probe", m, seed, out, (str(m.probe),), values, study.repetitions, adapter, after)


def _stage1_step(study: Study, m: Method, seed: int) -> Step:
    log_dir = _stage1_dir(study, m.id, seed)
    own = {
        "data": {"root": str(study.traversal)},
        **({"model": _backbone(study)} if _backbone(study) else {}),
        "seed_everything": seed,
        # TensorBoardLogger writes to save_dir/name/version: OUT/<entry>/run<seed>/stage1
        "trainer": {"logger": {"init_args": {"save_dir": str(study.out / m.id), "name": f"run{seed}",
                                             "version": "stage1"}}},
    }
    values = merge(own, study.overrides.get("stage1", {}), m.stage1_overrides)
    return Step(f"{m.id}/run{seed}/stage1", "stage1", m, seed, log_dir, m.stage1, values, 0, log_dir / ADAPTER_FILE)


def _supervised_step(study: Study, m: Method, seed: int) -> Step:
    out = study.out / m.id / f"run{seed}"
    own = {"method": m.name, "seed": seed, "out_dir": str(out), "data": {"root": study.hazard},
           **_backbone(study), "cache_dir": _cache_dir(study), "protocol": dict(study.protocol)}
    values = merge(own, study.overrides.get("supervised", {}), m.overrides)
    return Step(f"{m.id}/run{seed}", "supervised", m, seed, out, (str(m.config),), values, study.repetitions)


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
                steps += [stage1, _probe_step(study, m, seed, stage1.adapter, (stage1.id,))]
            else:
                adapter = _stage1_dir(study, m.stage1_of, seed) / ADAPTER_FILE
                steps.append(_probe_step(study, m, seed, adapter, (f"{m.stage1_of}/run{seed}/stage1",)))
    missing = [(m.id, s) for m in study.methods if m.stage1_of
               for s in (m.seeds or study.seeds) if s not in (study.method(m.stage1_of).seeds or study.seeds)]
    if missing:
        entry, seed = missing[0]
        raise StudyError(f"{study.source}: {entry} reuses the Stage 1 of {study.method(entry).stage1_of}, which has "
                         f"no seed {seed}")
    return steps
