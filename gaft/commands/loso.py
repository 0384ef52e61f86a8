"""``gaft loso``: the repeated leave-one-scenario-out hazard protocol on a feature file (SPEC §9)."""

from __future__ import annotations

import argparse

HELP = "run the repeated-LOSO hazard protocol (probe, threshold, test) on a cached feature file"


def configure(parser: argparse.ArgumentParser) -> None:
    from gaft.heads.probe import ProbeConfig

    d = ProbeConfig()
    parser.add_argument("--features", required=True, help="feature file (.npz) of one backbone")
    parser.add_argument("--out", required=True, help="output directory (resumed when it holds the same protocol)")
    parser.add_argument("--repetitions", type=int, default=50, help="repetitions R (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="protocol seed; splits depend on it only (default: 0)")
    parser.add_argument("--folds", type=int, default=5, help="inner CV folds (default: %(default)s)")
    parser.add_argument("--beta", type=float, default=2.0, help="beta of F_beta (default: %(default)s)")
    parser.add_argument("--normal-split-by", choices=("frame", "sequence"), default="frame")
    parser.add_argument("--method", default=None, help="method name in summary.json (default: from the file)")
    parser.add_argument("--run", type=int, default=None, help="Stage-1 run index (default: from the file)")
    parser.add_argument("--adapter-params", type=int, default=None, help="trainable adapter parameters")
    parser.add_argument("--chunk", type=int, default=10, help="repetitions trained per batch (default: %(default)s)")
    parser.add_argument("--lr", type=float, default=d.lr, help="probe AdamW learning rate (default: %(default)s)")
    parser.add_argument("--steps", type=int, default=d.steps, help="probe full-batch steps (default: %(default)s)")
    parser.add_argument("--weight-decay", type=float, default=d.weight_decay, help="probe weight decay")
    parser.add_argument("--focal-alpha", type=float, default=d.alpha, help="focal alpha of positives")
    parser.add_argument("--focal-gamma", type=float, default=d.gamma, help="focal gamma")
    parser.add_argument("--no-tensorboard", action="store_true", help="do not write TensorBoard logs")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def format_summary(summary: dict) -> str:
    """Human-readable lines of a protocol summary."""
    m, ref = summary["metrics"], summary["references"]

    def ms(name: str) -> str:
        v = m[name]
        if v["mean"] is None:
            return "n/a"
        return f"{v['mean']:.4f}" + (f" ± {v['sd']:.4f}" if v["sd"] is not None else "")

    run = "" if summary["run"] is None else f", run {summary['run']}"
    return "\n".join(
        [
            f"{summary['method']}{run}: {summary['repetitions_done']} repetitions × "
            f"{len(summary['protocol']['scenarios'])} directions",
            f"  F2         {ms('f2')}",
            f"  recall     {ms('recall')}",
            f"  precision  {ms('precision')}",
            f"  inner-CV F2 {ms('inner_cv_f2')}, outer-train F2 {ms('outer_train_f2')}, "
            f"zero-recall directions {100 * (summary['zero_recall_rate'] or 0):.1f}%",
            f"  references: stratified random F2 {ref['stratified_random_f2']:.4f}, "
            f"always hazard F2 {ref['always_hazard_f2']:.4f} (test prevalence {ref['prevalence']:.4f})",
        ]
    )


def run(args: argparse.Namespace) -> int:
    import sys

    from gaft.evaluation.features import FeatureFileError
    from gaft.evaluation.protocol import ProtocolError, run_protocol
    from gaft.evaluation.splits import SplitError
    from gaft.heads.probe import ProbeConfig

    try:
        probe = ProbeConfig(
            lr=args.lr, steps=args.steps, weight_decay=args.weight_decay, alpha=args.focal_alpha, gamma=args.focal_gamma
        )
        summary = run_protocol(
            args.features,
            args.out,
            repetitions=args.repetitions,
            seed=args.seed,
            folds=args.folds,
            beta=args.beta,
            probe=probe,
            normal_split_by=args.normal_split_by,
            method=args.method,
            run=args.run,
            adapter_params=args.adapter_params,
            chunk=args.chunk,
            progress=not args.no_progress,
            tensorboard=not args.no_tensorboard,
        )
    except (FeatureFileError, ProtocolError, SplitError, ValueError) as err:
        print(f"gaft loso: {err}", file=sys.stderr)
        return 2
    print(format_summary(summary))
    print(f"results: {args.out}/results.csv, summary: {args.out}/summary.json")
    return 0
