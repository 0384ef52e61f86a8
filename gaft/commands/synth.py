"""``gaft synth``: write the synthetic forest benchmark (traversal RGB-D + hazard RGB) to a folder."""

from __future__ import annotations

import argparse

HELP = "generate the synthetic forest benchmark (Stage 1 RGB-D traversal + Stage 2 hazard set)"


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="output folder (created; must be empty or hold this dataset)")
    parser.add_argument("--preset", default="small", choices=("paper", "small", "tiny"),
                        help="paper: 3,000 traversal frames + the paper's hazard counts; small: the demo; "
                             "tiny: unit tests (default: small)")
    parser.add_argument("--scale", type=float, default=None,
                        help="factor on the paper's hazard counts (default: the preset's)")
    parser.add_argument("--traversal-frames", type=int, default=None,
                        help="number of traversal frames (default: the preset's)")
    parser.add_argument("--seed", type=int, default=0, help="dataset seed (default: 0)")
    parser.add_argument("--workers", type=int, default=1, help="worker processes (default: 1)")
    parser.add_argument("--preview", type=int, default=0, metavar="N",
                        help="write contact sheets of N frames per corpus (default: 0, none)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace a dataset with other settings (or other content) in --out")


def run(args: argparse.Namespace) -> int:
    import json
    import sys

    from gaft.data.synth import generate

    if args.workers < 1:
        print("gaft synth: --workers must be >= 1", file=sys.stderr)
        return 2
    try:
        meta = generate(args.out, preset=args.preset, seed=args.seed, scale=args.scale, workers=args.workers,
                        preview=args.preview, progress=True, traversal_frames=args.traversal_frames,
                        overwrite=args.overwrite)
    except (FileExistsError, ValueError) as err:
        print(f"gaft synth: {err}", file=sys.stderr)
        return 2
    print(json.dumps({k: meta[k] for k in ("preset", "seed", "scale", "counts", "elapsed_s", "frames_per_s")
                      if k in meta}, indent=2))
    return 0
