"""``python -m gaft.demo`` (what ``make demo`` runs): the synthetic benchmark, the stand-in backbone, the demo
study, its report and a deployed detector; timed.

1. ``gaft synth --out synth/small --preset small --workers 2`` and ``gaft synth --out synth/pretrain --preset
   pretrain --seed 1`` (each returns at once when its set is complete);
2. ``gaft pretrain --config configs/pretrain/demo.yaml``: the compact ViT pretrained by gaft on synthetic
   depth, a stand-in for DINOv2 (cached: returns at once when its weights are written);
3. ``gaft study --config configs/study/demo.yaml`` (resumable: a second demo skips what is done);
4. the deployment path on the study's GAFT QKV+MLP run 0: ``gaft probe fit`` (threshold on grouped
   out-of-fold scores) → ``gaft export`` (one detector bundle) → ``gaft detect --evaluate`` on the hazard set
   (per-frame CSV and the event-level metrics);
5. prints where the report and the detector are, and the wall-clock time of the whole and of each part.

Run it from the repository root: the study file and the configs it names are paths relative to it.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path

SYNTH_DIR = "synth/small"
PRETRAIN_SYNTH_DIR = "synth/pretrain"
PRETRAIN_SEED = 1  # the pretraining corpus's own seed (and its own scenes: docs/method.md §16)
PRETRAIN_CONFIG = "configs/pretrain/demo.yaml"
STUDY_FILE = "configs/study/demo.yaml"
STANDIN = "compact ViT pretrained by gaft on synthetic depth — a stand-in for DINOv2"


def _duration(seconds: float) -> str:
    minutes, sec = divmod(int(round(seconds)), 60)
    return f"{minutes} min {sec:02d} s"


def main(argv: Sequence[str] | None = None) -> int:
    """Run the demo; returns the exit status."""
    parser = argparse.ArgumentParser(prog="python -m gaft.demo", description=__doc__.splitlines()[0])
    parser.add_argument("--synth", default=SYNTH_DIR, metavar="DIR", help="synthetic set folder (default: %(default)s)")
    parser.add_argument("--pretrain_synth", default=PRETRAIN_SYNTH_DIR, metavar="DIR",
                        help="pretraining corpus folder (default: %(default)s)")
    parser.add_argument("--pretrain", default=PRETRAIN_CONFIG, metavar="FILE",
                        help="pretraining config (default: %(default)s)")
    parser.add_argument("--study", default=STUDY_FILE, metavar="FILE", help="study file (default: %(default)s)")
    parser.add_argument("--workers", type=int, default=2, help="synth worker processes (default: %(default)s)")
    args = parser.parse_args(argv)

    from rich.console import Console

    from gaft.pipelines.study import StudyError, load_study, run_study

    console = Console()
    for path in (args.study, args.pretrain):
        if not Path(path).is_file():
            print(f"gaft demo: {path} not found: run the demo from the repository root (make demo)", file=sys.stderr)
            return 2
    wall0 = time.perf_counter()
    try:
        data = {"data.traversal": f"{args.synth}/traversal", "data.hazard": f"{args.synth}/hazard"}
        study = load_study(args.study, data)
    except StudyError as err:
        console.print(f"gaft demo: {err}", markup=False)
        return 2
    times: dict[str, float] = {}
    if not _synth(args, study, console):
        return 2
    times["synth"] = time.perf_counter() - wall0

    console.rule(f"2/4  stand-in backbone: {STANDIN} (gaft pretrain --config {args.pretrain})")
    from gaft.cli import main as gaft

    if gaft(["pretrain", "--config", args.pretrain, "--data.root", f"{args.pretrain_synth}/traversal"]) != 0:
        console.print("gaft demo: gaft pretrain failed (see above)", markup=False)
        return 1
    times["pretrain"] = time.perf_counter() - wall0 - sum(times.values())

    console.rule(f"3/4  study {study.name} (gaft study --config {args.study})")
    try:
        outcome = run_study(study, console=console)
    except StudyError as err:
        console.print(f"gaft demo: {err}", markup=False)
        return 2
    except KeyboardInterrupt:
        console.print("demo interrupted; run it again to continue where it stopped")
        return 130
    times["study"] = time.perf_counter() - wall0 - sum(times.values())

    deployed = None
    if outcome.complete:
        console.rule("4/4  deployment (gaft probe fit -> gaft export -> gaft detect)")
        deployed = deploy(study, f"{args.synth}/hazard", console)
        if deployed is None:
            return 1
    times["deploy"] = time.perf_counter() - wall0 - sum(times.values())
    _summary(console, study, outcome, deployed, time.perf_counter() - wall0, times)
    return 0 if outcome.complete else 1


def _synth(args, study, console) -> bool:
    """Both synthetic sets (the benchmark, the pretraining corpus); False (after saying why) on failure."""
    from gaft.data.synth import generate

    console.rule("1/4  synthetic forest benchmark and pretraining corpus (gaft synth --preset small, pretrain)")
    t0 = time.perf_counter()
    try:
        meta = generate(args.synth, preset="small", seed=0, workers=args.workers, progress=True)
        pre = generate(args.pretrain_synth, preset="pretrain", seed=PRETRAIN_SEED, workers=args.workers,
                       progress=True)
    except FileExistsError as err:
        console.print(f"gaft demo: {err}", markup=False)
        console.print(f"(a set made by another version of the generator: remove {args.synth}, {args.pretrain_synth} "
                      f"and {study.out}, whose results were computed on them, then run the demo again)", markup=False)
        return False
    counts = meta["counts"]
    hazard = counts["hazard"]
    positives = sum(hazard[k]["frames"] for k in ("log", "protrusion"))
    console.print(f"{args.synth}: {counts['traversal']['frames']} RGB-D traversal frames, {positives} hazard frames, "
                  f"{hazard['normal']['frames']} normal frames; {args.pretrain_synth}: "
                  f"{pre['counts']['traversal']['frames']} RGB-D pretraining frames of their own scenes "
                  f"({_duration(time.perf_counter() - t0)})")
    return True


def _summary(console, study, outcome, deployed, wall: float, times: dict[str, float]) -> None:
    console.rule("demo")
    console.print(f"backbone: {study.backbone_name} ({STANDIN}): {study.backbone_weights}")
    if outcome.report_dir is not None:
        console.print(f"report:  {outcome.report_dir / 'report.md'}")
        console.print(f"figure:  {outcome.report_dir / 'figure2.png'}")
        console.print(f"tables:  {outcome.report_dir}/table{{1,2,3}}.md, paired.md (CSV beside them)")
    console.print(f"runs:    {study.out} (TensorBoard: tensorboard --logdir {study.out})")
    if deployed is not None:
        console.print(f"detector: {deployed / 'detector'} (load it with gaft.HazardDetector.load); "
                      f"detections and events: {deployed / 'detect'}")
    if outcome.report_dir is not None and (outcome.report_dir / "report.json").is_file():
        for line in verdict(json.loads((outcome.report_dir / "report.json").read_text())):
            console.print(line, markup=False)
    split = ", ".join(f"{k} {_duration(v)}" for k, v in times.items())
    # wall clock only: the study's steps are children of its fork server, so this process cannot sum their CPU
    console.print(f"time:    {_duration(wall)} wall clock ({split}) on {os.cpu_count()} cores")


def verdict(report: dict, reference: str = "gaft_qkv_mlp") -> list[str]:
    """What the report says about held-out hazard types, in words: GAFT against frozen, supervised PEFT and
    always-hazard, with the paired 95 % intervals (docs/method.md §16: the demo states it, whichever way)."""
    f2 = {row["method"]: row.get("f2_mean") for row in report.get("table1", [])}
    gaft, always = f2.get(reference), f2.get("always_hazard")
    if gaft is None:
        return []
    lines = [f"held-out hazard types (LOSO F2): {reference} {gaft:.4f}, always-hazard {always:.4f}"]
    for pair in report.get("paired", []):
        if pair.get("a") != reference or pair.get("delta_f2") is None:
            continue
        beats = pair["low"] > 0
        lines.append(f"  vs {pair['name_b']}: ΔF2 {pair['delta_f2']:+.4f} [{pair['low']:.4f}, {pair['high']:.4f}] "
                     f"({'GAFT better, interval above 0' if beats else 'not better: the interval reaches 0'})")
    if always is not None and not gaft > always:
        lines.append(f"  warning: {reference} is no better than an alarm on every frame on hazard types its probe "
                     "was not fitted on: its probe transfers nothing to unseen hazard types (docs/method.md §16)")
    return lines


def deploy(study, hazard: str, console) -> Path | None:
    """Probe, bundle and detections of the study's GAFT QKV+MLP run 0 into ``OUT/deploy``; ``None`` on failure."""
    from gaft.cli import main as gaft

    out = study.out / "deploy"
    adapter = study.out / "gaft_qkv_mlp" / "run0" / "stage1" / "checkpoints" / "best.adapter.safetensors"
    # the backbone and image size of the study's Stage 2 steps, so the probe pairs with the study's features
    img_size = study.overrides.get("probe", {}).get("model", {}).get("backbone", {}).get("img_size", 224)
    backbone = ["--backbone.name", study.backbone_name or "tiny", "--backbone.img_size", str(img_size)]
    if study.backbone_weights:
        backbone += ["--backbone.weights", study.backbone_weights]
    size = [f"--model.{b[2:]}" if b.startswith("--") else b for b in backbone]
    size += ["--data.size", str(img_size), "--data.num_workers", "2", "--trainer.accelerator", "cpu"]
    steps = [
        ("probe fit", ["probe", "fit", "--config", "configs/probe/gaft.yaml", "--data.root", hazard, *size,
                       "--model.adapter", str(adapter), "--model.method", "gaft_qkv_mlp", "--model.run", "0",
                       "--model.cache_dir", str(study.out / "cache" / "features"), "--threshold_by", "cv",
                       "--out", str(out / "probe")]),
        ("export", ["export", *backbone, "--adapter", str(adapter), "--probe", str(out / "probe"),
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
