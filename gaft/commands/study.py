"""``gaft study``: run the Stage 1 fits and Stage 2 evaluations of a study that are missing, then the report."""

from __future__ import annotations

import argparse

HELP = "run a study (methods × seeds × protocol): the missing Stage 1 fits and Stage 2 evaluations, then the report"


def configure(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Run the steps of a study file (configs/study/*.yaml) that are not finished, then build the report in "
        "OUT/report. Resumable: finished steps are skipped, a half-done Stage 1 fit resumes from its last "
        "checkpoint and a half-done evaluation from its first unfinished repetition. Interrupt it at any time "
        "and rerun the same command."
    )
    parser.add_argument("--config", required=True, metavar="FILE", help="study file")
    parser.add_argument("--out", metavar="DIR", help="study folder (default: the file's 'out')")
    parser.add_argument("--data.traversal", dest="traversal", metavar="DIR", help="Stage 1 RGB-D traversal set")
    parser.add_argument("--data.hazard", dest="hazard", metavar="DIR", help="Stage 2 hazard set")
    parser.add_argument("--backbone.weights", dest="weights", metavar="FILE", help="backbone weights file")
    parser.add_argument("--backbone.name", dest="backbone", metavar="NAME", help="backbone preset")
    parser.add_argument("--seeds", metavar="N|A,B,..", help="number of seeds, or a comma-separated list")
    parser.add_argument("--repetitions", type=int, metavar="R", help="LOSO repetitions of every evaluation")
    parser.add_argument("--methods", metavar="ID,..", help="run only these entries (comma-separated ids)")
    parser.add_argument("--max-steps", type=int, metavar="N", help="stop after running N steps")
    parser.add_argument("--no-report", action="store_true", help="do not build the report at the end")
    parser.add_argument("--dry-run", action="store_true", help="list the steps, their state and commands; run nothing")
    parser.add_argument("--verbose", action="store_true", help="show each step's output here, not in OUT/logs")


def run(args: argparse.Namespace) -> int:
    import sys

    from gaft.study import StudyError, describe_plan, load_study, run_study, select_methods

    overrides = {
        "out": args.out,
        "data.traversal": args.traversal,
        "data.hazard": args.hazard,
        "backbone.weights": args.weights,
        "backbone.name": args.backbone,
        "seeds": args.seeds,
        "protocol.repetitions": args.repetitions,
    }
    try:
        study = load_study(args.config, overrides)
        if args.methods:
            study = select_methods(study, [m.strip() for m in args.methods.split(",") if m.strip()])
        if args.dry_run:
            for step_id, state, command in describe_plan(study):
                print(f"{state:<8} {step_id}\n         {command}")
            return 0
        if args.max_steps is not None and args.max_steps < 0:
            raise StudyError("--max-steps must be >= 0")
        outcome = run_study(study, max_steps=args.max_steps, verbose=args.verbose, report=not args.no_report)
    except StudyError as err:
        print(f"gaft study: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    if outcome.failed is not None:
        return 1
    return 0
