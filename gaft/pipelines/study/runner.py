"""Running a study: every step that is not done, each in a child process, then the report.

Each step runs in a child process (forked from a fork server once Lightning is imported, on Linux; a
fresh interpreter elsewhere): Lightning, seeds, thread settings and warning filters of one step cannot
leak into the next, memory is returned after every fit, and an interrupted step leaves only what its own
atomic writes left, which is what resuming relies on. Forking saves the seconds an interpreter needs to
import Lightning, per step.

In the child a step is a call of a pipeline function: ``fit`` and ``test`` go to
:func:`gaft.pipelines.lightning.lightning_cli`, ``supervised`` to
:func:`gaft.pipelines.supervised.instantiate` and ``.run()``; both take the step's config files and then
its values as one more config (JSON text), so a step's log begins with the equivalent ``gaft`` command.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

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

# Imported once by the fork server, so every step starts with them loaded. The server itself never runs
# torch, so its children inherit no thread pools (forking a process whose OpenMP pool has run deadlocks).
PRELOAD = ("lightning.pytorch", "lightning.pytorch.cli", "gaft.pipelines.lightning", "gaft.pipelines.hazard",
           "gaft.pipelines.supervised", "gaft.modules.stage1")


# one step in a child process --------------------------------------------------------------------


def execute(command: str, configs: Sequence[str], values: Mapping[str, Any]) -> int:
    """Run one step in this process: the pipeline function of ``command`` on its configs and values."""
    argv = []
    for config in configs:
        argv += ["--config", str(config)]
    argv += ["--config", json.dumps(values)]
    if command == "supervised":
        from gaft.pipelines.supervised import instantiate

        baseline = instantiate(argv)
        summary = baseline.run()
        print(f"{baseline.method} seed {baseline.seed}: {summary['repetitions_done']} repetitions; "
              f"results in {baseline.out_dir}")
        return 0
    from gaft.pipelines.lightning import lightning_cli

    sys.argv = ["gaft", command, *argv]  # LightningCLI compares its args with sys.argv
    lightning_cli([command, *argv])
    return 0


def run_step(step: Step, log: Path | None) -> int:
    """Run ``step`` in a child process; its output goes to ``log`` (or this terminal). Returns its exit status.

    On Linux the child is forked from a fork server that imported the heavy modules once (Lightning alone
    takes seconds to import, per step); elsewhere it is a fresh interpreter.
    """
    if log is not None:
        log.parent.mkdir(parents=True, exist_ok=True)
        with open(log, "ab") as handle:
            handle.write(f"$ {step.command_line()}\n".encode())
    spec = {"command": step.command, "configs": list(step.configs), "values": step.values}
    if sys.platform.startswith("linux"):
        return _run_forked(spec, log)
    code = ("import json, sys; from gaft.pipelines.study.runner import execute; "
            "sys.exit(execute(**json.loads(sys.argv[1])))")
    command = [sys.executable, "-c", code, json.dumps(spec)]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    if log is None:
        return subprocess.call(command, env=env)
    with open(log, "ab") as handle:
        return subprocess.call(command, env=env, stdout=handle, stderr=subprocess.STDOUT)


def _child(spec: dict[str, Any], log: str | None) -> None:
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
    try:
        code = execute(**spec)
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
    sys.exit(code)


def _run_forked(spec: dict[str, Any], log: Path | None) -> int:
    import multiprocessing

    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(list(PRELOAD))
    process = context.Process(target=_child, args=(spec, None if log is None else str(log)))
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


# the study --------------------------------------------------------------------------------------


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


def _duration(seconds: float) -> str:
    minutes, sec = divmod(int(round(seconds)), 60)
    return f"{minutes}m{sec:02d}s" if minutes else f"{seconds:.1f}s"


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
        study: from :func:`gaft.pipelines.study.load_study` or :func:`gaft.pipelines.study.parse_study`.
        max_steps: stop after running this many steps (skipped ones do not count); the study is then
            incomplete and a later call resumes it.
        runner: ``runner(step, log) -> exit status`` (default :func:`run_step`, a child process); it gets
            the step as it runs now (:func:`gaft.pipelines.study.state.step_to_run`).
        verbose: step output on this terminal instead of ``OUT/logs/<step>.log``.
        report: build the report when every step is done.
        console: a ``rich.console.Console`` (default: a new one on stdout).
    """
    from rich.console import Console

    console = console or Console()
    runner = runner or run_step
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
    records: list[StepRecord] = []

    def note(record: StepRecord) -> None:
        records.append(record)
        append_log(study.out, asdict(record))

    executed = 0
    failed = None
    for k, (step, state) in enumerate(zip(steps, states, strict=True), start=1):
        # recomputed: a step may have been finished by its Stage 1 twin meanwhile
        remaining = sum(step_state(s) != DONE for s in steps[k:])
        head = f"[{k}/{len(steps)}] {step.title}"
        if state == DONE:
            note(StepRecord(step.id, "skipped"))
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
        now = step_to_run(step)
        try:
            code = runner(now, log)
        except KeyboardInterrupt:
            note(StepRecord(step.id, "failed", time.perf_counter() - t0, 130))
            console.print(f"[yellow]interrupted during {step.id}; rerun the same command to resume[/]")
            raise
        seconds = time.perf_counter() - t0
        executed += 1
        if code == 0 and step.kind == "stage1":
            if step.adapter is None or not step.adapter.is_file():
                code = -1
            else:
                record_fit_end(now, seconds)
        if code == 0 and step.kind != "stage1" and step_state(step) != DONE:
            summary = read_summary(step.out) or {}
            got = (summary.get("protocol") or {}).get("repetitions")
            console.print(f"[red]{step.id} finished but its summary holds {summary.get('repetitions_done')} of "
                          f"{got} repetitions, not the study's {step.repetitions}[/]: the config must take the "
                          "study's protocol settings")
            code = -1
        note(StepRecord(step.id, ("resumed" if resuming else "ran") if code == 0 else "failed", seconds, code))
        if code != 0:
            failed = records[-1]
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
        table.add_row(r.step, r.status, _duration(r.seconds) if r.seconds else "—")
    console.print(table)
    ran = sum(r.status in ("ran", "resumed") for r in outcome.records)
    skipped = sum(r.status == "skipped" for r in outcome.records)
    state = "complete" if outcome.complete else ("failed" if outcome.failed else "incomplete")
    console.print(f"study {state}: {ran} ran, {skipped} skipped, {_duration(outcome.seconds)}")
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
