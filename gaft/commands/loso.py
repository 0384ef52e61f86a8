"""Run the repeated leave-one-scenario-out hazard protocol on a feature file (docs/method.md §9).

    gaft loso --features runs/probe/frozen_rollout/features_mean.npz --out runs/probe/frozen_mean \\
              --protocol.repetitions 50 --method frozen_mean

Every protocol setting is a ``--protocol.*`` key (``--protocol.folds``, ``--protocol.probe.steps``, ...), with
the defaults of :class:`gaft.evaluation.protocol.ProtocolConfig`; ``--config FILE`` reads them from YAML.
"""

from __future__ import annotations

HELP = "run the repeated-LOSO hazard protocol (probe, threshold, test) on a cached feature file"


def add_arguments(parser) -> None:
    from gaft.evaluation.protocol import ProtocolConfig

    parser.add_argument("--features", required=True, help="feature file (.npz) of one backbone")
    parser.add_argument("--out", required=True, help="output directory (resumed when it holds the same protocol)")
    parser.add_dataclass_arguments(ProtocolConfig, "protocol")
    parser.add_argument("--method", type=str | None, default=None,
                        help="method name in summary.json (default: from the file)")
    parser.add_argument("--run", type=int | None, default=None, help="Stage-1 run index (default: from the file)")
    parser.add_argument("--adapter_params", type=int | None, default=None,
                        help="trainable adapter parameters (default: from the file)")


def format_summary(summary: dict) -> str:
    """Human-readable lines of a protocol summary."""
    m, ref = summary["metrics"], summary["references"]

    def ms(name: str) -> str:
        v = m.get(name) or {"mean": None}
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
            f"  events: recall {ms('event_recall')}, lead {ms('mean_lead_frames')} frames, "
            f"false alarms per 1,000 normal frames {ms('false_alarms_per_1k')}",
            f"  references: stratified random F2 {ref['stratified_random_f2']:.4f}, "
            f"always hazard F2 {ref['always_hazard_f2']:.4f} (test prevalence {ref['prevalence']:.4f})",
        ]
    )


def run(cfg) -> int:
    import sys

    from gaft.evaluation.features import FeatureFileError
    from gaft.evaluation.protocol import ProtocolError, run_protocol
    from gaft.evaluation.splits import SplitError

    meta = {"method": cfg.method, "run": cfg.run, "adapter_params": cfg.adapter_params}
    try:
        summary = run_protocol(cfg.features, cfg.out, cfg.protocol, meta)
    except (FeatureFileError, ProtocolError, SplitError, ValueError) as err:
        print(f"gaft loso: {err}", file=sys.stderr)
        return 2
    print(format_summary(summary))
    print(f"results: {cfg.out}/results.csv, summary: {cfg.out}/summary.json")
    return 0
