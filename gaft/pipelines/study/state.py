"""What a study folder holds, by file checks: each step done / partial / todo, the study record, the log.

- ``OUT/study.json``: the resolved study; it binds the folder to its data, backbone and protocol, so a
  rerun with other settings is refused, naming the differing keys;
- a step's own files (see :func:`step_state`); a finished Stage 1 fit gets ``done.json`` from the study;
- ``OUT/study_log.jsonl``: one line per step and attempt (ran / resumed / skipped / failed, seconds).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

from gaft.io import write_json
from gaft.pipelines.study.plan import Step
from gaft.pipelines.study.schema import Study, StudyError, merge
from gaft.records import differences

DONE, PARTIAL, TODO = "done", "partial", "todo"
LAST_CHECKPOINT = "checkpoints/last.ckpt"
STAGE1_DONE = "done.json"
LOG_FILE = "study_log.jsonl"
STUDY_FILE = "study.json"
FIXED_KEYS = ("data", "backbone", "protocol")  # what must agree between a study folder and a rerun into it


def read_summary(out: Path) -> dict[str, Any] | None:
    """``OUT/summary.json`` of an evaluation, or ``None`` when it is missing or unreadable."""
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
    summary = read_summary(step.out)
    if summary is not None and summary.get("repetitions_done") == step.repetitions \
            and (summary.get("protocol") or {}).get("repetitions") == step.repetitions:
        return DONE
    return PARTIAL if (step.out / "results.csv").is_file() else TODO


def step_to_run(step: Step) -> Step:
    """The step as it runs now: a half-done fit resumes from its last checkpoint."""
    if step.kind == "stage1" and (step.out / LAST_CHECKPOINT).is_file():
        # "last": the Trainer finds OUT/<entry>/run<seed>/stage1/checkpoints/last.ckpt through the fixed logger
        # path. A file path would make LightningCLI re-read the module's hyperparameters from the checkpoint as
        # config values, which Stage 1's recorded hyperparameters are not.
        return replace(step, values=merge(step.values, {"ckpt_path": "last"}))
    return step


def record_fit_end(step: Step, seconds: float) -> None:
    """Mark a Stage 1 fit finished (``done.json``): what ran, for how long, and the adapter it left."""
    write_json(step.out / STAGE1_DONE, {"command": step.command, "configs": list(step.configs),
                                        "values": step.values, "seconds": round(seconds, 2),
                                        "adapter": str(step.adapter)})


def check_folder(study: Study) -> None:
    """Bind the study folder to its data, backbone and protocol, so that runs of different studies never mix.

    Writes ``OUT/study.json`` (only when it changes: its time tells whether the report is current).
    """
    file = study.out / STUDY_FILE
    record = {"name": study.name, "source": study.source, **study.fixed()}
    if file.is_file():
        try:
            previous = json.loads(file.read_text())
        except json.JSONDecodeError as err:
            raise StudyError(f"{file}: not valid JSON (line {err.lineno}); remove it or use another 'out'") from err
        differing = differences({k: previous.get(k) for k in FIXED_KEYS}, {k: record[k] for k in FIXED_KEYS})
        if differing:
            raise StudyError(f"{study.out} holds a study with other settings ({'; '.join(differing)}); use another "
                             "'out' (--out DIR) or the same settings")
    record.update(methods=[asdict(m) for m in study.methods], seeds=list(study.seeds))
    if not file.is_file() or json.loads(file.read_text()) != json.loads(json.dumps(record)):
        write_json(file, record)


def append_log(out: Path, record: Mapping[str, Any]) -> None:
    """One line of ``OUT/study_log.jsonl``, with the time."""
    with open(out / LOG_FILE, "a") as handle:
        handle.write(json.dumps({**record, "time": time.strftime("%Y-%m-%dT%H:%M:%S")}) + "\n")


def read_log(out: str | os.PathLike) -> list[dict[str, Any]]:
    """The records of ``OUT/study_log.jsonl``, oldest first."""
    file = Path(out) / LOG_FILE
    return [json.loads(line) for line in file.read_text().splitlines() if line.strip()] if file.is_file() else []


def report_is_current(study: Study, run_dirs: Sequence[Path]) -> bool:
    """``OUT/report/report.json`` is newer than every evaluation's summary and the study record."""
    report = study.out / "report" / "report.json"
    if not report.is_file():
        return False
    newest = max([(d / "summary.json").stat().st_mtime for d in run_dirs] + [(study.out / STUDY_FILE).stat().st_mtime])
    return report.stat().st_mtime >= newest
