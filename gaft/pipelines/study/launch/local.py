"""Several steps of a study at once on one machine (``gaft study --parallel N``).

:func:`schedule` walks the plan's dependency graph with :class:`graphlib.TopologicalSorter` (a step is
ready when the steps of its ``after`` are done): up to N ready steps run at once, in plan order, each in
a slot (:class:`~gaft.pipelines.study.child.Pin`: a GPU of ``CUDA_VISIBLE_DEVICES`` round-robin, and an
even share of the CPU threads). A failed step holds back only what depends on it: the independent steps
go on, and the study ends failed. The same walk serves submitit's local executor
(:mod:`gaft.pipelines.study.launch.slurm`), which has no dependencies of its own.

:class:`LocalPool` starts each step as a child of the fork server, as the sequential runner does, and pins
it at the start of the child (:func:`~gaft.pipelines.study.child.apply_pin`). One process per step rather
than :class:`concurrent.futures.ProcessPoolExecutor`: a pool whose worker dies (the kernel's OOM killer, a
crash in a native library) is broken and ends every sibling with it, while a study wants the other fits to
finish; and a step must not reuse a worker that ran another.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from graphlib import TopologicalSorter
from pathlib import Path
from typing import Any

from gaft.pipelines.study.child import Pin, start_step
from gaft.pipelines.study.plan import Step
from gaft.pipelines.study.runner import (
    StepRecord,
    StudyRun,
    duration,
    finish,
)
from gaft.pipelines.study.state import DONE, PARTIAL, step_to_run


@dataclass(eq=False)
class Running:
    """A step started by :func:`schedule`: what runs, where, since when, and the launcher's handle on it."""

    step: Step
    ran: Step  # the step as it runs (a partial fit resumes: step_to_run)
    slot: int
    pin: Pin
    log: Path | None
    resuming: bool
    t0: float = field(default_factory=time.perf_counter)
    handle: Any = None  # a multiprocessing process, a submitit job


def visible_devices() -> list[str]:
    """The CUDA devices this process may use, as ``CUDA_VISIBLE_DEVICES`` names them (none: no GPU)."""
    given = os.environ.get("CUDA_VISIBLE_DEVICES")
    if given is not None:
        names = [d.strip() for d in given.split(",") if d.strip()]
        # CUDA ignores everything from the first invalid entry on ("-1" hides every device)
        valid = []
        for name in names:
            if name.startswith("-"):
                break
            valid.append(name)
        return valid
    import torch

    return [str(i) for i in range(torch.cuda.device_count())]  # NVML: CUDA itself stays uninitialised here


def local_pins(parallel: int, devices: Sequence[str] | None = None, cpus: int | None = None) -> list[Pin]:
    """The ``parallel`` slots of the local machine: GPUs round-robin over ``devices`` (default: the visible ones),
    and the CPU cores (default: those this process may run on) shared evenly, at least one thread each."""
    if parallel < 1:
        raise ValueError(f"parallel must be >= 1, got {parallel}")
    devices = visible_devices() if devices is None else list(devices)
    if cpus is None:
        cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    threads = max(1, cpus // parallel)
    return [Pin(devices[k % len(devices)] if devices else None, threads) for k in range(parallel)]


def schedule(
    run: StudyRun,
    pins: Sequence[Pin],
    start: Callable[[Running], Any],
    wait: Callable[[list[Running]], list[Running]],
    settle: Callable[[Running, float], tuple[int, str | None]],
    stop: Callable[[list[Running]], None],
    log_records: bool = True,
) -> StepRecord | None:
    """Run the steps of ``run`` that are not done, up to ``len(pins)`` at once, each after its ``after``.

    ``start(item)`` launches a step and returns a handle; ``wait(items)`` blocks until at least one has
    ended and returns those; ``settle(item, seconds)`` gives its ``(exit status, problem)``; ``stop(items)``
    ends what still runs on an interrupt. ``log_records``: append the outcomes to ``study_log.jsonl`` (a
    submitit job writes its own). Returns the first failure.
    """
    console, steps = run.console, run.steps
    order = {s.id: k for k, s in enumerate(steps)}
    todo = _pending(run)
    by_id = {s.id: s for s in todo}
    state_of = {s.id: st for s, st in zip(steps, run.states, strict=True)}
    sorter = TopologicalSorter({s.id: [a for a in s.after if a in by_id] for s in todo})
    sorter.prepare()
    ready: list[Step] = []
    free = list(range(len(pins)))
    running: list[Running] = []
    started: set[str] = set()
    failed: StepRecord | None = None
    launched = 0
    try:
        while True:
            ready = sorted([*ready, *(by_id[i] for i in sorter.get_ready())], key=lambda s: order[s.id])
            while ready and free and (run.max_steps is None or launched < run.max_steps):
                step = ready.pop(0)
                started.add(step.id)
                if step.kind == "probe" and step.adapter is not None and not step.adapter.is_file():
                    console.print(f"[red]{run.head(step)}: its adapter {step.adapter} does not exist[/] "
                                  "(its Stage 1 did not finish)")
                    failed = failed or StepRecord(step.id, "failed")
                    continue
                slot = free.pop(0)
                item = Running(step, step_to_run(step), slot, pins[slot], run.log(step),
                               state_of[step.id] == PARTIAL)
                item.handle = start(item)
                running.append(item)
                launched += 1
                where = pins[slot].describe()
                console.print(f"{run.head(step)}: {'resuming' if item.resuming else 'running'}"
                              f"{f' ({where})' if where else ''}; {len(running)} running, {run.elapsed()} so far")
            if not running:
                break
            for item in wait(running):
                running.remove(item)
                free = sorted([*free, item.slot])
                seconds = time.perf_counter() - item.t0
                code, problem = settle(item, seconds)
                status = ("resumed" if item.resuming else "ran") if code == 0 else "failed"
                run.note(StepRecord(item.step.id, status, seconds, code), log=log_records)
                if code == 0:
                    sorter.done(item.step.id)
                    console.print(f"{run.head(item.step)}: finished in {duration(seconds)}")
                else:
                    failed = failed or run.records[-1]
                    run.report_failure(item.step, code, seconds, problem, item.log)
    except KeyboardInterrupt:
        stop(running)
        for item in running:
            run.note(StepRecord(item.step.id, "failed", time.perf_counter() - item.t0, 130), log=log_records)
        console.print("[yellow]interrupted; rerun the same command to resume[/]")
        raise
    _not_run(run, [s for s in todo if s.id not in started], launched)
    return failed


def _pending(run: StudyRun) -> list[Step]:
    """The steps that are not done, in plan order; the done ones are recorded as skipped."""
    todo = []
    for step, state in zip(run.steps, run.states, strict=True):
        if state == DONE:
            run.note(StepRecord(step.id, "skipped"))
            run.console.print(f"{run.head(step)}: done, skipped")
        else:
            todo.append(step)
    return todo


def _not_run(run: StudyRun, rest: list[Step], launched: int) -> None:
    """Record the steps that never started, and say why (--max_steps, or a failed step they depend on)."""
    run.records += [StepRecord(s.id, "not run") for s in rest]
    if rest:
        why = "as asked (--max_steps)" if run.max_steps is not None and launched >= run.max_steps \
            else "after a failed step they depend on"
        run.console.print(f"{len(rest)} step(s) not run {why}; rerun to go on.")


class LocalPool:
    """Launcher of ``gaft study --parallel N``: up to N independent steps at once, each a fork-server child
    pinned to its slot (:func:`local_pins`)."""

    def __init__(self, parallel: int, devices: Sequence[str] | None = None, cpus: int | None = None) -> None:
        self.pins = local_pins(parallel, devices, cpus)

    def __call__(self, run: StudyRun) -> StepRecord | None:
        from multiprocessing.connection import wait as wait_for

        run.console.print(f"{len(self.pins)} steps at once: "
                          + "; ".join(f"slot {k}: {p.describe()}" for k, p in enumerate(self.pins)))

        def start(item: Running):
            return start_step(item.ran, item.log, item.pin)

        def wait(items: list[Running]) -> list[Running]:
            ended = set(wait_for([item.handle.sentinel for item in items]))
            return [item for item in items if item.handle.sentinel in ended]

        def settle(item: Running, seconds: float) -> tuple[int, str | None]:
            item.handle.join()
            code = item.handle.exitcode
            return finish(item.step, item.ran, int(code if code is not None else 1), seconds)

        def stop(items: list[Running]) -> None:
            # the children got the same SIGINT and are closing their files; give them a moment, then stop them
            deadline = time.monotonic() + 10
            for item in items:
                item.handle.join(timeout=max(0.0, deadline - time.monotonic()))
            for item in items:
                if item.handle.is_alive():
                    item.handle.terminate()
                    item.handle.join()

        return schedule(run, self.pins, start, wait, settle, stop)
