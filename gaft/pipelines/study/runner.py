"""Running a study: every step that is not done, each in a child process (:mod:`~gaft.pipelines.study.child`),
then the report. A step's log begins with the equivalent ``gaft`` command.

How the steps are launched is a :data:`Launcher`: by default one after another (:func:`run_sequential`);
:mod:`gaft.pipelines.study.launch` runs independent steps at once on one machine or as submitit jobs. Every
launcher runs a step through :func:`execute` and checks what it left with :func:`finish`, so the files are
the same whichever ran them.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from gaft.pipelines.study.child import run_step
from gaft.pipelines.study.plan import Step, plan_study
from gaft.pipelines.study.schema import Study, StudyError, missing_files
from gaft.pipelines.study.state import (
    DONE,
    PARTIAL,
    append_log,
    check_folder,
    read_summary,
    record_fit_end,
    report_is_current,
    step_state,
    step_to_run,
)

Runner = Callable[[Step, Path | None], int]

# what a step left ------------------------------------------------------------------------------


def finish(step: Step, ran: Step, code: int, seconds: float) -> tuple[int, str | None]:
    """Check what a step left after its command returned ``code``: ``(code, problem)``.

    A Stage 1 fit that returned 0 must have left its adapter; then it is marked finished (``done.json``).
    An evaluation must hold the study's repetitions. ``ran`` is the step as it ran (:func:`step_to_run`).
    """
    if code != 0:
        return code, None
    if step.kind == "stage1":
        if step.adapter is None or not step.adapter.is_file():
            return -1, f"{step.id} finished without writing its adapter {step.adapter}"
        record_fit_end(ran, seconds)
        return 0, None
    if step_state(step) != DONE:
        summary = read_summary(step.out) or {}
        got = (summary.get("protocol") or {}).get("repetitions")
        return -1, (f"{step.id} finished but its summary holds {summary.get('repetitions_done')} of {got} "
                    f"repetitions, not the study's {step.repetitions}: the config must take the study's protocol "
                    "settings")
    return 0, None


def log_path(study: Study, step: Step, rank: int = 0) -> Path:
    """``OUT/logs/<step>.log`` (``.rank<k>.log`` for the other processes of a multi-process job)."""
    name = step.id.replace("/", "_") + ("" if rank == 0 else f".rank{rank}")
    return study.out / "logs" / f"{name}.log"


# the study --------------------------------------------------------------------------------------


@dataclass
class StepRecord:
    """What happened to one step in one call of :func:`run_study`."""

    step: str
    status: str  # ran | resumed | skipped | failed | not run | submitted | queued | running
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


@dataclass
class StudyRun:
    """One call of :func:`run_study`, as a launcher sees it: the steps, their states, where output goes.

    A launcher runs the steps that are not done (``states[k] != DONE``) and calls :meth:`note` once per step.
    """

    study: Study
    steps: list[Step]
    states: list[str]
    console: Any
    verbose: bool = False
    max_steps: int | None = None
    start: float = 0.0
    records: list[StepRecord] | None = None

    def __post_init__(self) -> None:
        self.records = [] if self.records is None else self.records

    def note(self, record: StepRecord, log: bool = True) -> None:
        """Keep ``record`` for the summary table, and append it to ``OUT/study_log.jsonl`` (unless ``log`` is
        false: a submitit job writes its own outcome there)."""
        self.records.append(record)
        if log:
            append_log(self.study.out, asdict(record))

    def log(self, step: Step) -> Path | None:
        """Where the step's output goes: ``OUT/logs/<step>.log``, or this terminal when run verbose."""
        return None if self.verbose else log_path(self.study, step)

    def head(self, step: Step) -> str:
        return f"[{self.steps.index(step) + 1}/{len(self.steps)}] {step.title}"

    def elapsed(self) -> str:
        return duration(time.perf_counter() - self.start)

    def report_failure(self, step: Step, code: int, seconds: float, problem: str | None, log: Path | None) -> None:
        """A failed step on the console: its exit status, the end of its log and where the log is."""
        if problem:
            self.console.print(f"[red]{problem}[/]")
        self.console.print(f"[red]{self.head(step)}: failed (exit status {code}) after {duration(seconds)}[/]")
        if log is not None and log.is_file():
            tail = log.read_text(errors="replace").splitlines()[-25:]
            self.console.print("\n".join(tail), markup=False, highlight=False)
            self.console.print(f"full output: {log}")


# launches the steps of a study run; returns the first step that failed (None: none failed)
Launcher = Callable[[StudyRun], StepRecord | None]


def duration(seconds: float) -> str:
    """``1m05s``, or ``4.2s`` under a minute."""
    minutes, sec = divmod(int(round(seconds)), 60)
    return f"{minutes}m{sec:02d}s" if minutes else f"{seconds:.1f}s"


def run_sequential(run: StudyRun, runner: Runner | None = None) -> StepRecord | None:
    """The default launcher: every step that is not done, in plan order, one at a time; stops at a failure.

    ``runner(step, log) -> exit status`` runs one step (default :func:`run_step`, a child process).
    """
    runner = runner or run_step
    console, steps = run.console, run.steps
    executed = 0
    for k, (step, state) in enumerate(zip(steps, run.states, strict=True), start=1):
        # recomputed: a step may have been finished by its Stage 1 twin meanwhile
        remaining = sum(step_state(s) != DONE for s in steps[k:])
        head = run.head(step)
        if state == DONE:
            run.note(StepRecord(step.id, "skipped"))
            console.print(f"{head}: done, skipped ({remaining} remaining)")
            continue
        if run.max_steps is not None and executed >= run.max_steps:
            run.records += [StepRecord(s.id, "not run") for s in steps[k - 1:] if step_state(s) != DONE]
            console.print(f"stopped after {executed} step(s) as asked; {remaining + 1} remaining. Rerun to resume.")
            return None
        if step.kind == "probe" and step.adapter is not None and not step.adapter.is_file():
            console.print(f"[red]{head}: its adapter {step.adapter} does not exist[/] (its Stage 1 did not finish)")
            return StepRecord(step.id, "failed")
        resuming = state == PARTIAL
        console.print(f"{head}: {'resuming' if resuming else 'running'} ({remaining} more after it, "
                      f"{run.elapsed()} so far)")
        log = run.log(step)
        t0 = time.perf_counter()
        now = step_to_run(step)
        try:
            code = runner(now, log)
        except KeyboardInterrupt:
            run.note(StepRecord(step.id, "failed", time.perf_counter() - t0, 130))
            console.print(f"[yellow]interrupted during {step.id}; rerun the same command to resume[/]")
            raise
        seconds = time.perf_counter() - t0
        executed += 1
        code, problem = finish(step, now, code, seconds)
        run.note(StepRecord(step.id, ("resumed" if resuming else "ran") if code == 0 else "failed", seconds, code))
        if code != 0:
            run.report_failure(step, code, seconds, problem, log)
            return run.records[-1]
        console.print(f"{head}: finished in {duration(seconds)}")
    return None


def run_study(
    study: Study,
    *,
    max_steps: int | None = None,
    runner: Runner | None = None,
    verbose: bool = False,
    report: bool = True,
    console=None,
    launcher: Launcher | None = None,
) -> StudyOutcome:
    """Run every step of ``study`` that is not done, then build the report.

    Args:
        study: from :func:`gaft.pipelines.study.load_study` or :func:`gaft.pipelines.study.parse_study`.
        max_steps: stop after running this many steps (skipped ones do not count); the study is then
            incomplete and a later call resumes it.
        runner: ``runner(step, log) -> exit status`` of the sequential launcher (default :func:`run_step`, a
            child process); it gets the step as it runs now (:func:`gaft.pipelines.study.state.step_to_run`).
        verbose: step output on this terminal instead of ``OUT/logs/<step>.log``.
        report: build the report when every step is done.
        console: a ``rich.console.Console`` (default: a new one on stdout).
        launcher: how the steps run (default: :func:`run_sequential` with ``runner``); see
            :mod:`gaft.pipelines.study.launch` for steps at once on one machine or as submitit jobs.
    """
    from rich.console import Console

    console = console or Console()
    start = time.perf_counter()
    steps = plan_study(study)
    missing = missing_files(study)
    if missing:
        raise StudyError(f"{study.source}: config file(s) not found (paths are relative to the working directory): "
                         + "; ".join(missing))
    study.out.mkdir(parents=True, exist_ok=True)
    check_folder(study)
    states = [step_state(s) for s in steps]
    todo = sum(s != DONE for s in states)
    console.print(f"[bold]study {study.name}[/]: {len(steps)} steps, {len(steps) - todo} done, {todo} to run "
                  f"→ {study.out}")
    run = StudyRun(study, steps, states, console, verbose=verbose, max_steps=max_steps, start=start)
    failed = (launcher or (lambda r: run_sequential(r, runner)))(run)

    complete = failed is None and all(step_state(s) == DONE for s in steps)
    result = None
    if complete and report:
        result = _report(study, steps, console)
    outcome = StudyOutcome(run.records, result, complete, failed, time.perf_counter() - start)
    _print_table(console, outcome)
    return outcome


def _report(study: Study, steps: Sequence[Step], console) -> dict[str, Any]:
    from gaft.evaluation.report import build_report

    run_dirs = [s.out for s in steps if s.kind != "stage1"]
    out = study.out / "report"
    if report_is_current(study, run_dirs):
        console.print(f"report: up to date, skipped → {out}")
        result = json.loads((out / "report.json").read_text())
    else:
        console.print(f"report of {len(run_dirs)} evaluations ({study.report.draws} bootstrap draws) ...")
        result = build_report(run_dirs, out, reference=study.report.reference, draws=study.report.draws,
                              seed=study.report.seed, progress=console.is_terminal)
    for line in result.get("notes", []):
        console.print(f"note: {line}", markup=False, highlight=False)
    return {**result, "out_dir": str(out)}


def _print_table(console, outcome: StudyOutcome) -> None:
    from rich.table import Table

    table = Table(title="study steps", show_lines=False)
    for column in ("step", "status", "time"):
        table.add_column(column, justify="right" if column == "time" else "left")
    for r in outcome.records:
        table.add_row(r.step, r.status, duration(r.seconds) if r.seconds else "—")
    console.print(table)
    ran = sum(r.status in ("ran", "resumed") for r in outcome.records)
    skipped = sum(r.status == "skipped" for r in outcome.records)
    waiting = sum(r.status in ("submitted", "queued", "running") for r in outcome.records)
    state = "complete" if outcome.complete else ("failed" if outcome.failed else "incomplete")
    jobs = f", {waiting} queued or running as jobs (gaft study --status)" if waiting else ""
    console.print(f"study {state}: {ran} ran, {skipped} skipped{jobs}, {duration(outcome.seconds)}")
    if outcome.report_dir is not None:
        console.print(f"report: {outcome.report_dir / 'report.md'} (figure: {outcome.report_dir / 'figure2.png'})")


def describe_plan(study: Study) -> list[str]:
    """Every step as ``gaft study --dry_run`` shows it: state and id, command, config files, values (JSON)."""
    lines = []
    for step in plan_study(study):
        now = step_to_run(step)
        lines += [f"{step_state(step):<8} {step.id}",
                  f"         gaft {now.command} --config {' --config '.join(now.configs)}",
                  f"         values: {json.dumps(now.values, separators=(', ', ': '))}"]
    return lines
