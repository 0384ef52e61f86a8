"""Launchers of a study's steps beyond one at a time: several at once on one machine, or submitit jobs.

A launcher is a callable given to :func:`gaft.pipelines.study.run_study` (``launcher=``); every one runs a
step through the same in-process call (:func:`gaft.pipelines.study.child.execute_logged`) and checks what
it left with the same :func:`gaft.pipelines.study.runner.finish`, and every step writes to its fixed
folder, so the files are the same whichever launcher ran them.

- :class:`~gaft.pipelines.study.launch.local.LocalPool` (``gaft study --parallel N``): up to N independent
  steps at once, each a child of the fork server pinned to its own GPU or share of the CPU threads;
- :class:`~gaft.pipelines.study.launch.slurm.SubmititLauncher` (``gaft study --launcher submitit``): each
  step a SLURM job through submitit (or a local process with submitit's ``LocalExecutor``);
- :func:`~gaft.pipelines.study.launch.status.study_status` (``gaft study --status``): each step done,
  queued, running, failed, partial or todo, with its job and its log.

Order comes from the plan's dependency graph (:attr:`gaft.pipelines.study.plan.Step.after`: a Stage 2 step
after the Stage 1 fit of its adapter): the local pool and submitit's local executor start a step only once
those are done; on SLURM the scheduler holds it (``--dependency=afterok:JOB``).
"""

from gaft.pipelines.study.launch.local import LocalPool, local_pins
from gaft.pipelines.study.launch.slurm import SubmititLauncher, executor_parameters, job_state, run_job
from gaft.pipelines.study.launch.status import StepStatus, describe_status, study_status

__all__ = [
    "LocalPool",
    "StepStatus",
    "SubmititLauncher",
    "describe_status",
    "executor_parameters",
    "job_state",
    "local_pins",
    "run_job",
    "study_status",
]
