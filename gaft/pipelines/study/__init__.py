"""Studies (docs/method.md §11): methods × seeds × protocol settings, run as resumable steps, then the report.

A study file (``configs/study/*.yaml``, format in :mod:`~gaft.pipelines.study.schema`) lists methods, each a
kind of run built from existing config files: ``frozen`` (one Stage 2 evaluation, no seeds), ``gaft`` (per
seed: a Stage 1 fit, then Stage 2 on its adapter) and ``supervised`` (per seed: the supervised baseline).
:func:`plan_study` turns it into :class:`Step` s, each a command (``fit``, ``test``, ``supervised``), its
config files and a nested mapping of values over them, with a fixed output folder, so whether a step is
finished is a file check (:func:`step_state`); :func:`run_study` runs what is missing, each step in a child
process, then :func:`gaft.evaluation.report.build_report`.

- :mod:`~gaft.pipelines.study.schema`: the study file (:class:`Study`, :class:`Method`, :class:`ReportSettings`);
- :mod:`~gaft.pipelines.study.spec`: its keys and types as dataclasses, parsed by jsonargparse;
  :mod:`~gaft.pipelines.study.resources`: its ``slurm`` section; :mod:`~gaft.pipelines.study.values`:
  nested config values, dotted keys, layers merged;
- :mod:`~gaft.pipelines.study.plan`: study → steps (pure);
- :mod:`~gaft.pipelines.study.state`: done / partial / todo, ``study.json``, ``study_log.jsonl``;
- :mod:`~gaft.pipelines.study.runner`: steps in child processes, then the report;
- :mod:`~gaft.pipelines.study.launch`: steps at once on one machine (:class:`LocalPool`), as submitit jobs
  (:class:`SubmititLauncher`), and where each step stands (:func:`study_status`).

Layout of the study folder ``OUT``::

    OUT/study.json                     the resolved study (a rerun with other data/backbone/protocol is refused)
    OUT/<entry>/loso/                  frozen: Stage 2 (results.csv, summary.json)
    OUT/<entry>/run<seed>/stage1/      gaft: Stage 1 (TensorBoard, config.yaml, checkpoints/, done.json)
    OUT/<entry>/run<seed>/loso/        gaft: Stage 2
    OUT/<entry>/run<seed>/             supervised: results.csv, summary.json
    OUT/cache/features/                feature cache shared by every Stage 2 step
    OUT/logs/<step>.log                output of each step, after its command line (unless run verbose)
    OUT/study_log.jsonl                one line per step and attempt: ran / resumed / skipped / failed, seconds;
                                       submitted (job id, folder, the jobs it waits for) with submitit
    OUT/slurm/<job id>/                submitit's files of each job (sbatch script, pickles, job logs)
    OUT/report/                        Tables 1-3, paired ΔF2, Figure 2 of every finished evaluation
"""

from gaft.pipelines.study.child import Pin, execute, run_step
from gaft.pipelines.study.launch import LocalPool, StepStatus, SubmititLauncher, describe_status, study_status
from gaft.pipelines.study.plan import ADAPTER_FILE, Step, plan_study
from gaft.pipelines.study.runner import (
    Launcher,
    StepRecord,
    StudyOutcome,
    StudyRun,
    describe_plan,
    run_sequential,
    run_study,
)
from gaft.pipelines.study.schema import (
    KINDS,
    STEP_KINDS,
    Method,
    ReportSettings,
    Study,
    StudyError,
    load_study,
    missing_files,
    parse_study,
    select_methods,
)
from gaft.pipelines.study.state import DONE, PARTIAL, TODO, read_log, step_state, step_to_run

__all__ = [
    "ADAPTER_FILE",
    "DONE",
    "KINDS",
    "Launcher",
    "LocalPool",
    "PARTIAL",
    "Pin",
    "STEP_KINDS",
    "TODO",
    "Method",
    "ReportSettings",
    "Step",
    "StepRecord",
    "StepStatus",
    "Study",
    "StudyError",
    "StudyOutcome",
    "StudyRun",
    "SubmititLauncher",
    "describe_plan",
    "describe_status",
    "execute",
    "load_study",
    "missing_files",
    "parse_study",
    "plan_study",
    "read_log",
    "run_sequential",
    "run_step",
    "run_study",
    "select_methods",
    "step_state",
    "step_to_run",
    "study_status",
]
