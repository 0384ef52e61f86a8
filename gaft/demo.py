"""``python -m gaft.demo`` (what ``make demo`` runs): the synthetic benchmark, the demo study, its report; timed.

1. ``gaft synth --out synth/small --preset small --workers 2`` (returns at once when the set is complete);
2. ``gaft study --config configs/study/demo.yaml`` (resumable: a second demo skips what is done);
3. the deployment path on the study's GAFT QKV+MLP run 0: ``gaft probe fit`` (threshold on held-out
   scenarios) → ``gaft export`` (one detector bundle) → ``gaft detect --evaluate`` on the hazard set
   (per-frame CSV and the event-level metrics);
4. prints where the report and the detector are, and the wall-clock time of the whole.

Run it from the repository root: the study file and the configs it names are paths relative to it.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path

SYNTH_DIR = "synth/small"
STUDY_FILE = "configs/study/demo.yaml"


def _duration(seconds: float) -> str:
    minutes, sec = divmod(int(round(seconds)), 60)
    return f"{minutes} min {sec:02d} s"


def main(argv: Sequence[str] | None = None) -> int:
    """Run the demo; returns the exit status."""
    parser = argparse.ArgumentParser(prog="python -m gaft.demo", description=__doc__.splitlines()[0])
    parser.add_argument("--synth", default=SYNTH_DIR, metavar="DIR", help="synthetic set folder (default: %(default)s)")
    parser.add_argument("--study", default=STUDY_FILE, metavar="FILE", help="study file (default: %(default)s)")
    parser.add_argument("--workers", type=int, default=2, help="synth worker processes (default: %(default)s)")
    args = parser.parse_args(argv)

    from rich.console import Console

    from gaft.data.synth import generate
    from gaft.pipelines.study import StudyError, load_study, run_study

    console = Console()
    if not Path(args.study).is_file():
        print(f"gaft demo: {args.study} not found: run the demo from the repository root (make demo)", file=sys.stderr)
        return 2
    wall0 = time.perf_counter()
    try:
        data = {"data.traversal": f"{args.synth}/traversal", "data.hazard": f"{args.synth}/hazard"}
        study = load_study(args.study, data)
    except StudyError as err:
        console.print(f"gaft demo: {err}", markup=False)
        return 2

    console.rule("1/3  synthetic forest benchmark (gaft synth --preset small)")
    try:
        meta = generate(args.synth, preset="small", seed=0, workers=args.workers, progress=True)
    except FileExistsError as err:
        console.print(f"gaft demo: {err}", markup=False)
        console.print(f"(a set made by another version of the generator: remove {args.synth} and {study.out}, "
                      "whose results were computed on it, then run the demo again)", markup=False)
        return 2
    counts = meta["counts"]
    hazard = counts["hazard"]
    positives = sum(hazard[k]["frames"] for k in ("log", "protrusion"))
    console.print(f"{args.synth}: {counts['traversal']['frames']} RGB-D traversal frames, {positives} hazard frames, "
                  f"{hazard['normal']['frames']} normal frames ({_duration(time.perf_counter() - wall0)})")
    synth_wall = time.perf_counter() - wall0

    console.rule(f"2/3  study {study.name} (gaft study --config {args.study})")
    try:
        outcome = run_study(study, console=console)
    except StudyError as err:
        console.print(f"gaft demo: {err}", markup=False)
        return 2
    except KeyboardInterrupt:
        console.print("demo interrupted; run it again to continue where it stopped")
        return 130

    deployed = None
    if outcome.complete:
        console.rule("3/3  deployment (gaft probe fit -> gaft export -> gaft detect)")
        deployed = deploy(study, f"{args.synth}/hazard", console)
        if deployed is None:
            return 1

    wall = time.perf_counter() - wall0
    console.rule("demo")
    if outcome.report_dir is not None:
        console.print(f"report:  {outcome.report_dir / 'report.md'}")
        console.print(f"figure:  {outcome.report_dir / 'figure2.png'}")
        console.print(f"tables:  {outcome.report_dir}/table{{1,2,3}}.md, paired.md (CSV beside them)")
    console.print(f"runs:    {study.out} (TensorBoard: tensorboard --logdir {study.out})")
    if deployed is not None:
        console.print(f"detector: {deployed / 'detector'} (load it with gaft.HazardDetector.load); "
                      f"detections and events: {deployed / 'detect'}")
    # wall clock only: the study's steps are children of its fork server, so this process cannot sum their CPU
    console.print(f"time:    {_duration(wall)} wall clock (synth {_duration(synth_wall)}) on {os.cpu_count()} cores")
    return 0 if outcome.complete else 1


def deploy(study, hazard: str, console) -> Path | None:
    """Probe, bundle and detections of the study's GAFT QKV+MLP run 0 into ``OUT/deploy``; ``None`` on failure."""
    from gaft.cli import main as gaft

    out = study.out / "deploy"
    adapter = study.out / "gaft_qkv_mlp" / "run0" / "stage1" / "checkpoints" / "best.adapter.safetensors"
    size = ["--model.backbone.name", "tiny", "--data.num_workers", "2", "--trainer.accelerator", "cpu"]
    steps = [
        ("probe fit", ["probe", "fit", "--config", "configs/probe/gaft.yaml", "--data.root", hazard, *size,
                       "--model.adapter", str(adapter), "--model.method", "gaft_qkv_mlp", "--model.run", "0",
                       "--model.cache_dir", str(study.out / "cache" / "features"), "--threshold_by", "loso",
                       "--out", str(out / "probe")]),
        ("export", ["export", "--backbone.name", "tiny", "--adapter", str(adapter), "--probe", str(out / "probe"),
                    "--out", str(out / "detector")]),
        ("detect", ["detect", "--detector", str(out / "detector"), "--input", hazard, "--out", str(out / "detect"),
                    "--evaluate", "--alarm", "2/3"]),
    ]
    for name, argv in steps:
        console.print(f"$ gaft {' '.join(argv)}", markup=False)
        if gaft(argv) != 0:
            console.print(f"gaft demo: gaft {name} failed (see above)", markup=False)
            return None
    return out


if __name__ == "__main__":
    sys.exit(main())
