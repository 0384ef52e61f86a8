"""Every step of a study a job through submitit (``gaft study --launcher submitit``), as DINOv2 launches its
training: ``submitit.AutoExecutor(folder=OUT/slurm/%j)``, ``update_parameters`` from the study's ``slurm``
section (:meth:`gaft.pipelines.study.schema.Study.resources`), one job array per group of like steps.

A job runs :func:`run_job`: the step in the job's own process (the same
:func:`~gaft.pipelines.study.child.execute_logged` a fork-server child runs, output in ``OUT/logs``), then
:func:`~gaft.pipelines.study.runner.finish`, then its outcome into ``OUT/study_log.jsonl``, so a finished
step is finished on disk whether or not ``gaft study`` still waits for it.

Dependencies, by executor:

- **SLURM** (``slurm.cluster: slurm``, the default where ``srun`` exists): everything is submitted at once;
  a Stage 2 job of a GAFT entry waits in the queue for its Stage 1 job (``--dependency=afterok:JOB``,
  ``--kill-on-invalid-dep=yes``: a failed fit cancels it instead of leaving it pending). The Stage 1
  fits are one job array, the supervised baselines another (one job per seed), the evaluations without a
  pending fit a third. ``gaft study`` returns once they are queued (``--wait``: it polls until they end
  and builds the report).
- **local** (``slurm.cluster: local``, submitit's ``LocalExecutor``: jobs as local processes,
  for tests and machines without SLURM): the executor has no dependencies, so ``gaft study`` holds a
  Stage 2 job back until its Stage 1 job is done (polling ``job.done()``), with at most ``--parallel N``
  jobs at once, pinned as :class:`~gaft.pipelines.study.launch.local.LocalPool` pins its children.

Each submission is a ``submitted`` line of the study log (job id, folder, log, the jobs it waits for).
A rerun skips what is done on disk, leaves jobs that are still queued or running alone (later steps wait
for them) and resubmits the failed ones (and those the scheduler no longer knows).
"""

from __future__ import annotations

import os
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from gaft.pipelines.study.child import Pin, apply_pin, execute_logged, write_command_line
from gaft.pipelines.study.launch.local import Running, local_pins, schedule
from gaft.pipelines.study.plan import Step
from gaft.pipelines.study.runner import (
    StepRecord,
    StudyRun,
    finish,
    log_path,
)
from gaft.pipelines.study.schema import Study, StudyError
from gaft.pipelines.study.state import DONE, PARTIAL, append_log, read_log, step_state, step_to_run

QUEUED, RUNNING, FINISHED, FAILED, UNKNOWN = "queued", "running", "finished", "failed", "unknown"
_SLURM_STATES = {
    QUEUED: {"PENDING", "REQUEUED", "REQUEUE_HOLD", "REQUEUE_FED", "CONFIGURING", "RESIZING", "SUSPENDED"},
    RUNNING: {"RUNNING", "COMPLETING", "STAGE_OUT", "SIGNALING"},
    FINISHED: {"COMPLETED"},
}
GENERIC = ("timeout_min", "mem_gb", "nodes", "cpus_per_task", "gpus_per_node", "tasks_per_node")  # submitit's names
SLURM_ONLY = ("partition", "account", "qos", "constraint", "exclude", "setup", "array_parallelism")


def require_submitit():
    try:
        import submitit
    except ImportError as err:
        raise StudyError("--launcher submitit needs submitit, the optional extra 'cluster': "
                         "pip install 'gaft[cluster]'") from err
    return submitit


def executor_parameters(resources: Mapping[str, Any], name: str, after: Sequence[str] = ()) -> dict[str, Any]:
    """``AutoExecutor.update_parameters`` arguments of a job with ``resources`` (a study's ``slurm`` values of
    one step kind) that waits for the jobs ``after``: submitit's generic names as they are, the SLURM ones
    prefixed (``slurm_partition``), the dependency an sbatch option (``slurm_additional_parameters``)."""
    parameters: dict[str, Any] = {"name": name}
    parameters.update({key: resources[key] for key in GENERIC if key in resources})
    parameters.update({f"slurm_{key}": resources[key] for key in SLURM_ONLY if key in resources})
    additional = dict(resources.get("additional_parameters") or {})
    if after:
        additional = {"dependency": "afterok:" + ":".join(after), "kill-on-invalid-dep": "yes", **additional}
    if additional:
        parameters["slurm_additional_parameters"] = additional
    return parameters


class StepFailed(RuntimeError):
    """A step's command failed in a submitit job (the job ends failed; its log says why)."""


def run_job(step: Step, out: str, log: str, pin: Pin | None = None) -> int:
    """What a submitit job runs: ``step`` in this process, its output appended to ``log``.

    Then the same checks as the other launchers (:func:`~gaft.pipelines.study.runner.finish`: ``done.json``
    of a fit) and the outcome as a line of ``OUT/study_log.jsonl``. In a job of several tasks (a multi-node
    fit: ``nodes``, ``tasks_per_node``), every task runs the step, Lightning's ``SLURMEnvironment`` gives
    each its rank, and only global rank 0 records anything; the others log to ``<step>.rank<k>.log``.
    Threads: ``pin`` (the local executor's slot), else ``SLURM_CPUS_PER_TASK``. Raises :class:`StepFailed`
    when the step failed, so that the job ends failed.
    """
    import submitit

    env = submitit.JobEnvironment()
    rank = env.global_rank
    if pin is None and os.environ.get("SLURM_CPUS_PER_TASK", "").isdigit():
        pin = Pin(threads=int(os.environ["SLURM_CPUS_PER_TASK"]))
    apply_pin(pin)
    study_out = Path(out)
    own_log = Path(log) if rank == 0 else Path(log).with_suffix(f".rank{rank}.log")
    resuming = step_state(step) == PARTIAL
    ran = step_to_run(step)
    write_command_line(ran, own_log)
    t0 = time.perf_counter()
    code = execute_logged({"command": ran.command, "configs": list(ran.configs), "values": ran.values}, own_log)
    seconds = time.perf_counter() - t0
    if rank != 0:
        if code != 0:
            raise StepFailed(f"{step.id} (rank {rank}): exit status {code}; log: {own_log}")
        return 0
    code, problem = finish(step, ran, code, seconds)
    if problem:
        with open(own_log, "a") as handle:
            handle.write(problem + "\n")
    append_log(study_out, {"step": step.id, "status": ("resumed" if resuming else "ran") if code == 0 else "failed",
                           "seconds": round(seconds, 2), "returncode": code, "launcher": "submitit",
                           "job_id": env.job_id})
    if code != 0:
        raise StepFailed(f"{step.id}: exit status {code}; log: {own_log}")
    return 0


def job_state(record: Mapping[str, Any]) -> str:
    """``queued``, ``running``, ``finished``, ``failed`` or ``unknown``: the job of a ``submitted`` record of
    the study log, from its result file (written when the job ends), else the scheduler (SLURM: ``sacct``)
    or, for the local executor, whether its process still lives."""
    submitit = require_submitit()
    from submitit.core.utils import JobPaths, pickle_load

    job_id, folder = str(record["job_id"]), record["folder"]
    paths = JobPaths(folder, job_id=job_id)
    if paths.result_pickle.exists():
        try:
            outcome, _ = pickle_load(paths.result_pickle)
        except Exception:  # being written, or cut short
            return UNKNOWN
        return FINISHED if outcome == "success" else FAILED
    if record.get("cluster") == "local":
        try:
            os.kill(int(job_id), 0)  # the job id of the local executor is its controller's process id
        except ProcessLookupError:
            return FAILED  # ended without a result: killed
        except (PermissionError, ValueError):
            return UNKNOWN
        return RUNNING
    state = submitit.SlurmJob(folder=folder, job_id=job_id).watcher.get_state(job_id, mode="force")
    state = (state or "UNKNOWN").split()[0]  # "CANCELLED by 1234"
    for ours, theirs in _SLURM_STATES.items():
        if state in theirs:
            return ours
    return UNKNOWN if state == "UNKNOWN" else FAILED


def latest_records(out: str | os.PathLike, status: str | None = None) -> dict[str, dict[str, Any]]:
    """The last line of the study log of each step (of that ``status`` when given; a skipped step's line
    says nothing new)."""
    latest: dict[str, dict[str, Any]] = {}
    for record in read_log(out):
        if "step" in record and record.get("status") != "skipped" and status in (None, record.get("status")):
            latest[record["step"]] = record
    return latest


class SubmititLauncher:
    """Launcher of ``gaft study --launcher submitit``: each step a submitit job (see the module docstring).

    ``cluster``: submitit's executor (``slurm`` or ``local``; default: the study's ``slurm.cluster``, else
    ``AutoExecutor.which()``: SLURM where ``srun`` exists). ``parallel``: jobs at once on the local executor.
    ``wait``: on SLURM, poll until every job ended (every ``poll_s`` seconds) instead of returning once
    they are queued.
    """

    def __init__(self, cluster: str | None = None, parallel: int = 1, wait: bool = False, poll_s: float = 1.0) -> None:
        self.cluster, self.parallel, self.wait, self.poll_s = cluster, parallel, wait, poll_s

    def __call__(self, run: StudyRun) -> StepRecord | None:
        submitit = require_submitit()
        study = run.study
        cluster = self.cluster or study.cluster or submitit.AutoExecutor.which()
        folder = job_folder(study)
        run.console.print(f"submitit ({cluster}): jobs in {study.out / 'slurm'}")

        def executor(kind: str, after: Sequence[str] = ()):
            ex = submitit.AutoExecutor(folder=folder, cluster=cluster)
            ex.update_parameters(**executor_parameters(study.resources(kind), f"gaft-{study.name}-{kind}", after))
            return ex

        def submitted(step: Step, job, pin: Pin | None, after: Sequence[str] = ()) -> None:
            append_log(study.out, {"step": step.id, "status": "submitted", "launcher": "submitit", "cluster": cluster,
                                   "job_id": str(job.job_id), "folder": str(folder), "log": str(log_path(study, step)),
                                   "after": list(after), **({"pin": pin.describe()} if pin else {})})

        if cluster == "local":
            return self._local(run, executor, submitted)
        return self._queue(run, cluster, executor, submitted)

    # the local executor: order kept here ------------------------------------------------------
    def _local(self, run: StudyRun, executor, submitted) -> StepRecord | None:
        study = run.study

        def start(item: Running):
            ex = executor(item.step.kind)
            # the local executor sets CUDA_VISIBLE_DEVICES to its first gpus_per_node devices: the slot decides,
            # and a machine without visible GPUs keeps none
            pin = Pin("" if item.pin.device is None else item.pin.device, item.pin.threads)
            job = ex.submit(run_job, item.step, str(study.out), str(log_path(study, item.step)), pin)
            submitted(item.step, job, pin)
            return job

        def wait(items: list[Running]) -> list[Running]:
            while True:
                ended = [item for item in items if item.handle.done()]
                if ended:
                    return ended
                time.sleep(self.poll_s)

        def settle(item: Running, seconds: float) -> tuple[int, str | None]:
            return _outcome(item.handle, item.step), None

        def stop(items: list[Running]) -> None:
            for item in items:
                item.handle.cancel(check=False)

        return schedule(run, local_pins(self.parallel), start, wait, settle, stop, log_records=False)

    # SLURM: order kept by the scheduler -------------------------------------------------------
    def _queue(self, run: StudyRun, cluster: str, executor, submitted) -> StepRecord | None:
        submitit = require_submitit()
        study, console = run.study, run.console
        latest = latest_records(study.out)
        jobs: dict[str, str] = {}  # step id → the job that will finish it (queued, running, or submitted now)
        pending: list[Step] = []
        for step, state in zip(run.steps, run.states, strict=True):
            if state == DONE:
                run.note(StepRecord(step.id, "skipped"))
                continue
            record = latest.get(step.id)
            if record is not None and record.get("status") == "submitted" and record.get("cluster") == cluster:
                now = job_state(record)
                if now in (QUEUED, RUNNING):
                    jobs[step.id] = str(record["job_id"])
                    run.note(StepRecord(step.id, now), log=False)
                    console.print(f"{run.head(step)}: job {record['job_id']} {now}, left alone")
                    continue
            pending.append(step)
        if run.max_steps is not None:
            pending, held = pending[: run.max_steps], pending[run.max_steps:]
            run.records += [StepRecord(s.id, "not run") for s in held]
        waiting: list[tuple[Step, Any]] = []

        def submit(kind: str, group: list[Step], after: Sequence[str] = ()) -> None:
            if not group:
                return
            ex = executor(kind, after)
            with ex.batch():  # one job array for the group (a single step: a plain job)
                delayed = [ex.submit(run_job, s, str(study.out), str(log_path(study, s))) for s in group]
            for step, job in zip(group, delayed, strict=True):
                jobs[step.id] = str(job.job_id)
                submitted(step, job, None, after)
                waiting.append((step, job))
                run.note(StepRecord(step.id, "submitted"), log=False)
                wait_note = f" after job {', '.join(after)}" if after else ""
                console.print(f"{run.head(step)}: job {job.job_id} submitted{wait_note}")

        for kind in ("stage1", "supervised"):
            submit(kind, [s for s in pending if s.kind == kind])
        free, held_back = [], []
        for step in (s for s in pending if s.kind == "probe"):
            unfinished = [a for a in step.after if a not in jobs and step_state_of(run, a) != DONE]
            if unfinished:
                held_back.append(step)
                continue
            after = [jobs[a] for a in step.after if a in jobs]
            if after:
                submit("probe", [step], after)  # its own dependency: a job on its own
            else:
                free.append(step)
        submit("probe", free)
        run.records += [StepRecord(s.id, "not run") for s in held_back]
        for step in held_back:
            console.print(f"[yellow]{run.head(step)}: not submitted: its Stage 1 is neither done nor submitted[/]")
        if not self.wait:
            if jobs:
                console.print(f"{len(jobs)} job(s) queued or running; `gaft study --status` shows them; rerun this "
                              "command once they ended to build the report")
            return None
        # --wait: the report needs every job ended
        watched = {step.id: job for step, job in waiting}
        for step_id, job_id in jobs.items():
            watched.setdefault(step_id, submitit.SlurmJob(folder=str(job_folder(study)), job_id=job_id))
        by_id = {s.id: s for s in run.steps}
        failed = None
        while watched:
            time.sleep(self.poll_s)
            for step_id in [i for i, job in watched.items() if job.done()]:
                step = by_id[step_id]
                code = _outcome(watched.pop(step_id), step)
                record = StepRecord(step_id, "ran" if code == 0 else "failed", returncode=code)
                run.records[:] = [r for r in run.records if r.step != step_id] + [record]
                if code != 0:
                    failed = failed or record
                    run.report_failure(step, code, 0.0, None, log_path(study, step))
                else:
                    console.print(f"{run.head(step)}: finished")
        return failed


def job_folder(study: Study) -> Path:
    """submitit's folder of the study's jobs: ``OUT/slurm/<job id>`` (scripts, pickles, job logs)."""
    return study.out / "slurm" / "%j"


def step_state_of(run: StudyRun, step_id: str) -> str:
    """The file state of a step of the run by id (a step outside the run: done when nothing says otherwise)."""
    for step in run.steps:
        if step.id == step_id:
            return step_state(step)
    return DONE


def _outcome(job, step: Step) -> int:
    """0 when the job ran the step to the end and the files say it is done, else 1."""
    try:
        job.result()
    except Exception:  # the step failed (StepFailed in the job), or the job was killed before it ended
        return 1
    return 0 if step_state(step) == DONE else 1
