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

How the steps are launched is a :data:`Launcher`: by default one after another (:func:`run_sequential`);
:mod:`gaft.pipelines.study.launch` runs independent steps at once on one machine or as submitit jobs. Every
launcher runs a step through :func:`execute` and checks what it left with :func:`finish`, so the files are
the same whichever ran them.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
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


@dataclass(frozen=True)
class Pin:
    """What one step may use when several run at once: a GPU (``CUDA_VISIBLE_DEVICES``) and CPU threads."""

    device: str | None = None  # a CUDA device ("": none); None leaves CUDA_VISIBLE_DEVICES alone
    threads: int | None = None  # torch / OpenMP threads; None leaves them as they are

    def describe(self) -> str:
        parts = [] if self.device is None else [f"GPU {self.device}" if self.device else "no GPU"]
        if self.threads:
            parts.append(f"{self.threads} thread{'s' if self.threads != 1 else ''}")
        return ", ".join(parts)


def apply_pin(pin: Pin | None) -> None:
    """Pin this process, at the start of a step, before it touches CUDA or runs a torch op.

    The fork server imported torch but never initialised CUDA nor ran an op: CUDA reads
    ``CUDA_VISIBLE_DEVICES`` when it initialises, in the child, and ``torch.set_num_threads`` works after
    import (the OpenMP pool does not exist yet). ``OMP_NUM_THREADS``/``MKL_NUM_THREADS`` reach the processes
    the step starts (data-loader workers set their own).
    """
    if pin is None:
        return
    if pin.device is not None:
        os.environ["CUDA_VISIBLE_DEVICES"] = pin.device
    if pin.threads:
        for name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ[name] = str(pin.threads)
        import torch

        torch.set_num_threads(pin.threads)


def redirect_output(log: str | os.PathLike) -> tuple[int, int]:
    """Append this process's stdout and stderr (file descriptors 1 and 2 too) to ``log``; returns copies of
    the previous descriptors 1 and 2."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_APPEND)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    # the inherited sys.stdout may not write to fd 1 (a test runner's capture): bind both to the log
    sys.stdout = open(1, "w", buffering=1, closefd=False)  # noqa: SIM115
    sys.stderr = open(2, "w", buffering=1, closefd=False)  # noqa: SIM115
    return saved


@contextmanager
def output_to(log: str | os.PathLike | None) -> Iterator[None]:
    """:func:`redirect_output` for a while: the previous streams come back afterwards."""
    if log is None:
        yield
        return
    streams = sys.stdout, sys.stderr
    saved = redirect_output(log)
    try:
        yield
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        sys.stdout, sys.stderr = streams
        for fd, previous in zip((1, 2), saved, strict=True):
            os.dup2(previous, fd)
            os.close(previous)


def write_command_line(step: Step, log: Path | None) -> None:
    """The step's equivalent ``gaft`` command at the top of (another attempt in) its log."""
    if log is not None:
        log.parent.mkdir(parents=True, exist_ok=True)
        with open(log, "ab") as handle:
            handle.write(f"$ {step.command_line()}\n".encode())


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


def run_step(step: Step, log: Path | None) -> int:
    """Run ``step`` in a child process; its output goes to ``log`` (or this terminal). Returns its exit status.

    On Linux the child is forked from a fork server that imported the heavy modules once (Lightning alone
    takes seconds to import, per step); elsewhere it is a fresh interpreter.
    """
    write_command_line(step, log)
    spec = _spec(step)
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


def _spec(step: Step) -> dict[str, Any]:
    return {"command": step.command, "configs": list(step.configs), "values": step.values}


def _child(spec: dict[str, Any], log: str | None, pin: Pin | None = None) -> None:
    import multiprocessing

    # a fork-server child inherits "forkserver" as its start method; its own data-loader workers should fork
    # from it as usual (a new fork server would import the whole stack again for every loader)
    multiprocessing.set_start_method("fork", force=True)
    if log is not None:  # for good: what the child prints while it exits belongs to the step's log too
        redirect_output(log)
    apply_pin(pin)
    sys.exit(execute_logged(spec, None))


def execute_logged(spec: Mapping[str, Any], log: str | os.PathLike | None) -> int:
    """:func:`execute` with this process's output appended to ``log`` (``None``: where it goes now); a
    traceback goes there too, and the exit status is returned.

    What the fork-server child of a step runs, and a submitit job (:func:`gaft.pipelines.study.launch.slurm.run_job`).
    """
    import traceback

    with output_to(log):
        try:
            return execute(**spec)
        except SystemExit as stop:  # a command's own exit (LightningCLI on a bad config)
            if isinstance(stop.code, str):
                print(stop.code, file=sys.stderr)
            return stop.code if isinstance(stop.code, int) else (0 if stop.code is None else 1)
        except Exception:
            traceback.print_exc()
            return 1


def child_context():
    """The ``multiprocessing`` context of step children: the fork server with :data:`PRELOAD` on Linux, else spawn."""
    import multiprocessing

    if not sys.platform.startswith("linux"):
        return multiprocessing.get_context("spawn")  # a fresh interpreter per step
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(list(PRELOAD))
    return context


def start_step(step: Step, log: Path | None, pin: Pin | None = None):
    """Start ``step`` in a child process (forked from the fork server) without waiting for it.

    Returns the ``multiprocessing`` process: wait on its ``sentinel``, read its ``exitcode``.
    """
    write_command_line(step, log)
    process = child_context().Process(target=_child, name=step.id,
                                      args=(_spec(step), None if log is None else str(log), pin))
    process.start()
    return process


def _run_forked(spec: dict[str, Any], log: Path | None) -> int:
    process = child_context().Process(target=_child, args=(spec, None if log is None else str(log)))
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
