"""``gaft report``: Tables 1-3, paired ΔF2 and Figure 2 from run directories."""

from __future__ import annotations

import argparse
import sys

HELP = "build the paper's tables, paired ΔF2 and Figure 2 from run directories (Markdown, CSV, PNG)"


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dirs", nargs="+", metavar="RUN_DIR", help="run directories, or folders searched for them")
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder of the report")
    parser.add_argument(
        "--reference",
        default="gaft_qkv_mlp",
        help="method compared with every other in paired ΔF2 (default: %(default)s)",
    )
    parser.add_argument("--draws", type=int, default=10_000, help="hierarchical-bootstrap draws (default: %(default)s)")
    parser.add_argument(
        "--seed", type=int, default=0, help="seed of the bootstrap and figure jitter (default: %(default)s)"
    )


def run(args: argparse.Namespace) -> int:
    from gaft.evaluation.report import build_report
    from gaft.evaluation.runs import RunDirectoryError

    try:
        result = build_report(
            args.run_dirs, args.out, reference=args.reference, draws=args.draws, seed=args.seed, progress=True
        )
    except (RunDirectoryError, ValueError) as err:
        print(f"gaft report: {err}", file=sys.stderr)
        return 2
    for note in result["notes"]:
        print(f"note: {note}", file=sys.stderr)
    print(f"report of {len(result['run_dirs'])} run directories written to {args.out}:")
    for name in sorted(result["files"]):
        print(f"  {name}")
    return 0
