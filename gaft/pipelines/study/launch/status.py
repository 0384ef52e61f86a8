"""``gaft study --status``: each step done, queued, running, failed, partial or todo, with its job and log.

The files decide first: a step whose files say done is done, whatever ran it. Otherwise the step's last
line in ``OUT/study_log.jsonl`` does: a ``submitted`` job is asked for its state
(:func:`gaft.pipelines.study.launch.slurm.job_state`: its result file, ``sacct``, or its process), a
``failed`` attempt is failed; with neither, the files say partial (a rerun resumes it) or todo.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from gaft.pipelines.study.launch.slurm import FAILED, FINISHED, QUEUED, RUNNING, job_state, latest_records
from gaft.pipelines.study.plan import Step, plan_study
from gaft.pipelines.study.runner import log_path
from gaft.pipelines.study.schema import Study
from gaft.pipelines.study.state import DONE, step_state

STATES = (DONE, QUEUED, RUNNING, FAILED, "partial", "todo", "unknown")


@dataclass(frozen=True)
class StepStatus:
    """Where one step stands: ``state`` (one of :data:`STATES`), its job if it has one, its log."""

    step: Step
    state: str
    job_id: str | None = None
    detail: str = ""  # e.g. "slurm, after 1234"
    log: Path | None = None


def _log_of(study: Study, step: Step, record: dict | None) -> Path | None:
    own = log_path(study, step)
    if own.is_file():
        return own
    if record is not None and record.get("job_id") and record.get("folder"):
        from submitit.core.utils import JobPaths  # a job that never reached the step: submitit's own log

        paths = JobPaths(record["folder"], job_id=str(record["job_id"]))
        for candidate in (paths.stderr, paths.stdout):
            if candidate.is_file():
                return candidate
    return None


def study_status(study: Study) -> list[StepStatus]:
    """The status of every step of the plan, in plan order (see the module docstring)."""
    latest = latest_records(study.out)
    jobs = latest_records(study.out, "submitted")
    out = []
    for step in plan_study(study):
        files = step_state(step)
        record, job = latest.get(step.id), jobs.get(step.id)
        if job is not None and (record or {}).get("job_id") != job["job_id"]:
            job = None  # a later attempt ran elsewhere (another launcher)
        if files == DONE:
            state = DONE
        elif record is None:
            state = files
        elif record.get("status") == "submitted":
            state = job_state(record)
            if state == FINISHED:  # the job ended, yet the files do not say done
                state = FAILED
        elif record.get("status") == "failed":
            state = FAILED
        else:
            state = files
        detail = "" if job is None else str(job.get("cluster", ""))
        if job is not None and state == QUEUED and job.get("after"):
            detail += f", after {', '.join(job['after'])}"
        out.append(StepStatus(step, state, None if job is None else str(job["job_id"]), detail,
                              _log_of(study, step, job)))
    return out


def describe_status(study: Study) -> list[str]:
    """The lines ``gaft study --status`` prints: a count per state, then one line per step."""
    statuses = study_status(study)
    counts = Counter(s.state for s in statuses)
    lines = [f"study {study.name}: {len(statuses)} steps: "
             + ", ".join(f"{counts[state]} {state}" for state in STATES if counts[state]) + f" → {study.out}"]
    width = max(len(s.step.id) for s in statuses)
    for s in statuses:
        job = f"job {s.job_id}" + (f" ({s.detail})" if s.detail else "") if s.job_id else ""
        lines.append(f"{s.state:<8} {s.step.id:<{width}}  {job:<28} {s.log or ''}".rstrip())
    return lines
