"""Tables 1-3, paired ΔF2 and Figure 2 from run directories (Markdown, CSV, PNG and report.md).

    gaft report runs/study/demo --out runs/study/demo/report --reference gaft_qkv_mlp

The options are the arguments of :func:`gaft.evaluation.report.build_report`.
"""

from __future__ import annotations

HELP = "build the paper's tables, paired ΔF2 and Figure 2 from run directories (Markdown, CSV, PNG)"


def add_arguments(parser) -> None:
    from gaft.evaluation.report import build_report

    parser.add_argument("run_dirs", nargs="+", help="run directories, or folders searched for them")
    parser.add_argument("--out", required=True, help="output folder of the report")
    parser.add_function_arguments(build_report, nested_key=None, skip={"run_dirs", "out_dir", "progress"})


def run(cfg) -> int:
    import sys

    from gaft.evaluation.report import build_report
    from gaft.evaluation.runs import RunDirectoryError

    try:
        result = build_report(cfg.run_dirs, cfg.out, reference=cfg.reference, draws=cfg.draws, seed=cfg.seed,
                              progress=True)
    except (RunDirectoryError, ValueError) as err:
        print(f"gaft report: {err}", file=sys.stderr)
        return 2
    for note in result["notes"]:
        print(f"note: {note}", file=sys.stderr)
    print(f"report of {len(result['run_dirs'])} run directories written to {cfg.out}:")
    for name in sorted(result["files"]):
        print(f"  {name}")
    return 0
