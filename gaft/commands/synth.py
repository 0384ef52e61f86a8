"""Write the synthetic forest benchmark (traversal RGB-D + hazard RGB) to a folder.

    gaft synth --out synth/small --preset small --workers 2 --preview 8

The options are the arguments of :func:`gaft.data.synth.generate`; a folder that holds the same dataset
half-written is completed, one with other settings is refused unless ``--overwrite true``.
"""

from __future__ import annotations

HELP = "generate the synthetic forest benchmark (Stage 1 RGB-D traversal + Stage 2 hazard set)"


def add_arguments(parser) -> None:
    from gaft.data.synth import generate

    parser.add_argument("--out", required=True, help="output folder (created; must be empty or hold this dataset)")
    parser.add_function_arguments(generate, nested_key=None, skip={"out_dir", "progress"})


def run(cfg) -> int:
    import json
    import sys

    from gaft.data.synth import generate

    if cfg.workers < 1:
        print("gaft synth: --workers must be >= 1", file=sys.stderr)
        return 2
    try:
        meta = generate(cfg.out, preset=cfg.preset, seed=cfg.seed, scale=cfg.scale, workers=cfg.workers,
                        preview=cfg.preview, progress=True, traversal_frames=cfg.traversal_frames,
                        overwrite=cfg.overwrite)
    except (FileExistsError, ValueError) as err:
        print(f"gaft synth: {err}", file=sys.stderr)
        return 2
    print(json.dumps({k: meta[k] for k in ("preset", "seed", "scale", "counts", "elapsed_s", "frames_per_s")
                      if k in meta}, indent=2))
    return 0
