"""Run the steps of a study file (configs/study/*.yaml) that are not finished, then build the report in OUT/report.

    gaft study --config configs/study/paper.yaml --data.traversal DIR --data.hazard DIR \\
               --backbone.weights dinov2_vits14_pretrain.pth
    gaft study --config configs/study/demo.yaml --dry_run              # every step, its state, configs, values
    gaft study --config configs/study/demo.yaml --only gaft_qkv,frozen_rollout --protocol.repetitions 3

``--config FILE`` reads the study file (format: :mod:`gaft.pipelines.study.schema`); its keys are this
command's options, so a dotted flag overrides one (``--data.hazard DIR``, ``--seeds 3``, ``--out DIR``,
``--backbone.weights FILE``, ``--protocol.repetitions 3``) and ``--print_config`` shows the result. A flag
into a mapping sets one entry of it, replacing that entry's value: ``--overrides.stage1.trainer
'{max_epochs: 1}'`` replaces the study's ``trainer`` overrides of Stage 1.

Resumable: finished steps are skipped, a half-done Stage 1 fit resumes from its last checkpoint and a
half-done evaluation from its first unfinished repetition. Interrupt it at any time and rerun the same
command.

Launchers (the files are the same whichever runs the steps):

    gaft study --config S.yaml --parallel 2                   # 2 independent steps at once, one GPU each
    gaft study --config S.yaml --launcher submitit --slurm.partition gpu --slurm.stage1.timeout_min 720
    gaft study --config S.yaml --status                       # done / queued / running / failed, job, log

``--launcher submitit`` (the optional extra ``cluster``) submits every step as a SLURM job, a Stage 2 job
after its Stage 1 job (``afterok``), with the resources of the study file's ``slurm`` section
(``--slurm.KEY`` for every job, ``--slurm.stage1.KEY`` for one kind); ``--slurm.cluster local`` runs the
jobs as local processes. A rerun leaves queued and running jobs alone and resubmits failed ones.
"""

from __future__ import annotations

HELP = "run a study (methods × seeds × protocol): the missing Stage 1 fits and Stage 2 evaluations, then the report"
RUN_FLAGS = ("config", "only", "max_steps", "no_report", "dry_run", "verbose", "launcher", "parallel", "status",
             "wait")


def add_study_arguments(parser) -> None:
    """The study file's keys as arguments of a jsonargparse parser, so ``--config FILE`` reads a study file
    and dotted flags override it (``--data.hazard DIR``, ``--protocol.repetitions 3``). Unset values are
    ``None`` (or empty), and :func:`parse_study` applies the defaults."""
    from typing import Any as AnyValue

    from gaft.pipelines.study.schema import SLURM_DEFAULTS, SLURM_KEYS, STEP_KINDS, ReportSettings

    parser.add_argument("--name", type=str | None, default=None, help="study name (default: the file's stem)")
    parser.add_argument("--out", type=str | None, default=None, help="study folder")
    parser.add_argument("--data.traversal", type=str | None, default=None, help="Stage 1 RGB-D traversal set")
    parser.add_argument("--data.hazard", type=str | None, default=None, help="Stage 2 hazard set")
    parser.add_argument("--backbone.name", type=str | None, default=None, help="backbone preset of every step")
    parser.add_argument("--backbone.weights", type=str | None, default=None, help="backbone weights file")
    parser.add_argument("--seeds", type=int | list[int] | str | None, default=None,
                        help="number of seeds, a list, or comma-separated seeds (default: 1)")
    parser.add_argument("--protocol", type=dict[str, AnyValue], default={},
                        help="ProtocolConfig fields of every evaluation (--protocol.repetitions 3)")
    defaults = ReportSettings()
    parser.add_argument("--report.reference", type=str | None, default=None,
                        help=f"reference method of the paired ΔF2 (default: {defaults.reference})")
    parser.add_argument("--report.draws", type=int | None, default=None,
                        help=f"bootstrap draws (default: {defaults.draws})")
    parser.add_argument("--report.seed", type=int | None, default=None,
                        help=f"bootstrap seed (default: {defaults.seed})")
    for kind, command in zip(STEP_KINDS, ("gaft fit", "gaft test", "gaft supervised"), strict=True):
        parser.add_argument(f"--overrides.{kind}", type=dict[str, AnyValue], default={},
                            help=f"values over the configs of every {kind} step ({command})")
    parser.add_argument("--slurm.cluster", type=str | None, default=None,
                        help="executor of --launcher submitit: slurm or local (default: slurm where srun exists)")
    flag_types = {list: list[str], dict: dict[str, AnyValue], (int, float): float}
    for key, (kind, meaning) in SLURM_KEYS.items():
        default = f" (default: {SLURM_DEFAULTS[key]})" if key in SLURM_DEFAULTS else ""
        parser.add_argument(f"--slurm.{key}", type=flag_types.get(kind, kind) | None, default=None,
                            help=f"every job: {meaning}{default}")
    for kind in STEP_KINDS:
        parser.add_argument(f"--slurm.{kind}", type=dict[str, AnyValue], default={},
                            help=f"job resources of the {kind} steps over the common ones "
                                 f"(--slurm.{kind}.timeout_min 60)")
    parser.add_argument("--methods", type=list[dict[str, AnyValue]] | None, default=None,
                        help="the entries (see the study file format in gaft.pipelines.study.schema)")


def add_arguments(parser) -> None:
    from typing import Literal

    add_study_arguments(parser)
    parser.add_argument("--only", type=list[str] | str | None, default=None,
                        help="run only these entries: ids, comma-separated (and the Stage 1 they reuse)")
    parser.add_argument("--max_steps", type=int | None, default=None, help="stop after running N steps")
    parser.add_argument("--no_report", type=bool, default=False, nargs="?", const=True,
                        help="do not build the report at the end")
    parser.add_argument("--dry_run", type=bool, default=False, nargs="?", const=True,
                        help="list the steps, their state, configs and values; run nothing")
    parser.add_argument("--verbose", type=bool, default=False, nargs="?", const=True,
                        help="show each step's output here, not in OUT/logs")
    parser.add_argument("--launcher", type=Literal["local", "submitit"], default="local",
                        help="local: steps on the local machine; submitit: each step a job (SLURM, or --slurm.cluster "
                             "local)")
    parser.add_argument("--parallel", type=int, default=1,
                        help="independent steps at once on one machine, each on its own GPU or share of the CPU "
                             "threads (with --launcher submitit and the local cluster: jobs at once)")
    parser.add_argument("--status", type=bool, default=False, nargs="?", const=True,
                        help="show each step: done / queued / running / failed / partial / todo, its job and log")
    parser.add_argument("--wait", type=bool, default=False, nargs="?", const=True,
                        help="--launcher submitit on SLURM: wait for the jobs, then build the report")


def _without_none(value):
    if isinstance(value, dict):
        return {k: _without_none(v) for k, v in value.items() if v is not None}
    return value


def _source(configs) -> str:
    files = [str(c) for c in configs or () if c is not None]
    return files[-1] if files else "<command line>"


def run(cfg) -> int:
    import sys

    from gaft.pipelines.study import (
        LocalPool,
        StudyError,
        SubmititLauncher,
        describe_plan,
        describe_status,
        parse_study,
        run_study,
        select_methods,
    )

    values = cfg.as_dict()
    raw = _without_none({k: v for k, v in values.items() if k not in RUN_FLAGS})
    only = cfg.only.split(",") if isinstance(cfg.only, str) else cfg.only
    try:
        study = parse_study(raw, _source(values.get("config")))
        if only:
            study = select_methods(study, [m.strip() for m in only if m.strip()])
        if cfg.dry_run:
            print("\n".join(describe_plan(study)))
            return 0
        if cfg.status:
            print("\n".join(describe_status(study)))
            return 0
        if cfg.max_steps is not None and cfg.max_steps < 0:
            raise StudyError("--max_steps must be >= 0")
        if cfg.parallel < 1:
            raise StudyError(f"--parallel must be >= 1, got {cfg.parallel}")
        launcher = None
        if cfg.launcher == "submitit":
            launcher = SubmititLauncher(parallel=cfg.parallel, wait=cfg.wait)
        elif cfg.parallel > 1:
            launcher = LocalPool(cfg.parallel)
        outcome = run_study(study, max_steps=cfg.max_steps, verbose=cfg.verbose, report=not cfg.no_report,
                            launcher=launcher)
    except StudyError as err:
        print(f"gaft study: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    return 1 if outcome.failed is not None else 0
