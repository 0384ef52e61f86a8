"""Compute the geometric prior M* and W_valid of every frame of an RGB-D traversal set (docs/method.md §4).

    gaft prior --data ROOT --out DIR --workers 2 --preview 8
    gaft prior --data ROOT --out DIR --prior HeightBand --prior.e_max 0.4

One DIR/<frame id>.npz per frame (float32 ``prior`` and ``valid`` at ``size``×``size``), DIR/prior.json (the
parameters; a later run with other parameters refuses to mix unless ``--overwrite true``), DIR/summary.json
and previews RGB | depth | height | M*. Resumable: frames with an npz are skipped. A bad frame is counted
under its reason and never stops the run. ``--prior`` is a prior variant by class (``Proximity``,
``HeightBand``, ``FixedPlane``, ``DepthOnly`` or a plugin's class path) with its init arguments as
``--prior.KEY VALUE``, as ``data.prior`` of a Stage 1 config.
"""

from __future__ import annotations

import sys

HELP = "compute the geometric prior M* (and W_valid) of every frame of an RGB-D traversal set"


def add_arguments(parser) -> None:
    from gaft.data.prior_job import compute_priors
    from gaft.priors.variants import GeometricPrior

    parser.add_argument("--data", required=True, help="traversal set folder (holds manifest.csv)")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--prior", type=GeometricPrior, default={"class_path": "gaft.priors.variants.Proximity"},
                        help="prior variant (class_path + init_args; default: Proximity with its defaults)")
    parser.add_function_arguments(compute_priors, nested_key=None, skip={"data", "out", "prior", "progress"})


def _fail(message: str) -> int:
    print(f"gaft prior: {message}", file=sys.stderr)
    return 2


def run(cfg) -> int:
    from pathlib import Path

    from gaft.data.prior_job import NothingProducedError, PriorCacheError, compute_priors
    from gaft.data.rgbd import DatasetError

    try:
        summary = compute_priors(cfg.data, cfg.out, cfg.prior, size=cfg.size, crop=cfg.crop, workers=cfg.workers,
                                 preview=cfg.preview, overwrite=cfg.overwrite,
                                 allow_outside_root=cfg.allow_outside_root)
    except NothingProducedError as exc:  # the run's report first, then why it produced nothing
        _report(exc.summary, Path(cfg.out))
        return _fail(str(exc))
    except (DatasetError, PriorCacheError) as exc:
        return _fail(str(exc))
    _report(summary, Path(cfg.out))
    return 0


def _report(summary: dict, out) -> None:
    print(f"prior {summary['variant']}: {summary['done']} frames computed ({summary['ok']} valid, "
          f"{summary['invalid_prior']} with an invalid prior), {summary['skipped']} already done, "
          f"{summary['unreadable']} unreadable, {summary['seconds']:.1f} s ({summary['frames_per_s']} frames/s) "
          f"-> {out}")
    if summary["failures"]:
        print("failures by reason: " + ", ".join(f"{k}: {v}" for k, v in summary["failures"].items()))
    for error in summary["errors"][:10]:
        print(f"  {error['frame']}: {error['message']}", file=sys.stderr)
    if summary["unreadable"] > 10:
        print(f"  ... {summary['unreadable'] - 10} more in summary.json", file=sys.stderr)
    for hint in summary.get("hints", []):
        print(f"hint: {hint}", file=sys.stderr)
