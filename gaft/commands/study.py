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
"""

from __future__ import annotations

HELP = "run a study (methods × seeds × protocol): the missing Stage 1 fits and Stage 2 evaluations, then the report"
RUN_FLAGS = ("config", "only", "max_steps", "no_report", "dry_run", "verbose")


def add_arguments(parser) -> None:
    from gaft.pipelines.study import add_study_arguments

    add_study_arguments(parser)
    parser.add_argument("--only", type=list[str] | str | None, default=None,
                        help="run only these entries: ids, comma-separated (and the Stage 1 they reuse)")
    parser.add_argument("--max_steps", type=int | None, default=None, help="stop after running N steps")
    parser.add_argument("--no_report", action="store_true", help="do not build the report at the end")
    parser.add_argument("--dry_run", action="store_true",
                        help="list the steps, their state, configs and values; run nothing")
    parser.add_argument("--verbose", action="store_true", help="show each step's output here, not in OUT/logs")


def _without_none(value):
    if isinstance(value, dict):
        return {k: _without_none(v) for k, v in value.items() if v is not None}
    return value


def _source(configs) -> str:
    files = [str(c) for c in configs or () if c is not None]
    return files[-1] if files else "<command line>"


def run(cfg) -> int:
    import sys

    from gaft.pipelines.study import StudyError, describe_plan, parse_study, run_study, select_methods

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
        if cfg.max_steps is not None and cfg.max_steps < 0:
            raise StudyError("--max_steps must be >= 0")
        outcome = run_study(study, max_steps=cfg.max_steps, verbose=cfg.verbose, report=not cfg.no_report)
    except StudyError as err:
        print(f"gaft study: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    return 1 if outcome.failed is not None else 0
