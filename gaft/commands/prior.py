"""``gaft prior``: compute the geometric prior M* and W_valid of every frame of a traversal set."""

from __future__ import annotations

import argparse
import sys

HELP = "compute the geometric prior M* (and W_valid) of every frame of an RGB-D traversal set"

SIZE, CROP = 224, 448  # SPEC §3: the working size and crop the command passes to compute_priors


def configure(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Compute M* and W_valid at 224x224 for every frame of ROOT/manifest.csv: one DIR/<frame id>.npz per "
        "frame, DIR/prior.json (the parameters; a later run with other parameters refuses to mix unless "
        "--overwrite), DIR/summary.json. Resumable: frames with an npz are skipped. A bad frame is counted "
        "under its reason and never stops the run."
    )
    parser.add_argument("--data", required=True, metavar="ROOT", help="traversal set folder (holds manifest.csv)")
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder")
    parser.add_argument("--variant", default="proximity", help="registered prior (default: proximity)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="params",
                        help="prior parameter, repeatable (e.g. --set lam=0.5 --set e_max=0.4); values are YAML")
    parser.add_argument("--seed", type=int, default=None, help="prior seed (RANSAC draws come from seed and frame id)")
    parser.add_argument("--workers", type=int, default=1, help="processes (default: 1, in this process)")
    parser.add_argument("--preview", type=int, default=0, metavar="N",
                        help="write N preview PNGs (RGB | depth | height | M*) to DIR/previews")
    parser.add_argument("--overwrite", action="store_true",
                        help="recompute every frame; with changed parameters the old npz files are removed first")


def parse_params(items: list[str]) -> dict:
    """``["lam=0.5", "max_tilt_deg=null"]`` → ``{"lam": 0.5, "max_tilt_deg": None}`` (values parsed as YAML)."""
    import yaml

    params = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"--set {item!r}: expected KEY=VALUE")
        params[key.strip()] = yaml.safe_load(value) if value.strip() else None
    return params


def _fail(message: str) -> int:
    print(f"gaft prior: {message}", file=sys.stderr)
    return 2


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from gaft.data.frame_prior import PriorCacheError, compute_priors
    from gaft.data.rgbd import DatasetError
    from gaft.priors.variants import build_prior
    from gaft.registry import RegistryError

    try:
        params = parse_params(args.params)
        if args.seed is not None:
            params["seed"] = args.seed
        prior = build_prior(args.variant, **params)
    except (ValueError, TypeError, RegistryError) as exc:
        return _fail(str(exc))
    try:
        summary = compute_priors(args.data, args.out, prior, size=SIZE, crop=CROP, workers=args.workers,
                                 preview=args.preview, overwrite=args.overwrite)
    except (DatasetError, PriorCacheError) as exc:
        return _fail(str(exc))
    _report(summary, Path(args.out))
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
