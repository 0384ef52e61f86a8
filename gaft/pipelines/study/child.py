"""One study step in a child process: forked from a fork server (Linux) or a fresh interpreter.

Each step runs in a child process: Lightning, seeds, thread settings and warning filters of one step cannot
leak into the next, memory is returned after every fit, and an interrupted step leaves only what its own
atomic writes left, which is what resuming relies on. Forking from a fork server that imported Lightning
once saves the seconds an interpreter needs to import it, per step.

In the child a step is a call of a pipeline function (:func:`execute`): ``fit`` and ``test`` go to
:func:`gaft.pipelines.lightning.lightning_cli`, ``supervised`` to
:func:`gaft.pipelines.supervised.instantiate` and ``.run()``; both take the step's config files and then
its values as one more config (JSON text). When several steps run at once each child is pinned
(:class:`Pin`) to a GPU and a share of the CPU threads.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gaft.pipelines.study.plan import Step, config_argv

# Imported once by the fork server, so every step starts with them loaded. The server itself never runs
# torch, so its children inherit no thread pools (forking a process whose OpenMP pool has run deadlocks).
PRELOAD = ("lightning.pytorch", "lightning.pytorch.cli", "gaft.pipelines.lightning", "gaft.pipelines.hazard",
           "gaft.pipelines.supervised", "gaft.modules.stage1")


def execute(command: str, configs: Sequence[str], values: Mapping[str, Any]) -> int:
    """Run one step in this process: the pipeline function of ``command`` on its configs and values."""
    argv = config_argv(configs, values)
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


def run_step(step: Step, log: Path | None) -> int:
    """Run ``step`` in a child process; its output goes to ``log`` (or this terminal). Returns its exit status.

    On Linux the child is forked from a fork server that imported the heavy modules once (Lightning alone
    takes seconds to import, per step); elsewhere it is a fresh interpreter.
    """
    write_command_line(step, log)
    spec = _spec(step)
    if sys.platform.startswith("linux"):
        return _run_forked(spec, log)
    code = ("import json, sys; from gaft.pipelines.study.child import execute; "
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
