"""Wall time of a tiny study run one step at a time and with ``gaft study --parallel N`` (docs/method.md §11).

Usage: python bench/study.py [--parallel 2] [--seeds 1] [--smoke]

The demo study (``configs/study/demo.yaml``: frozen, Sup-LoRA QKV, GAFT QKV, GAFT QKV+MLP) at test size on
the synthetic ``tiny`` set: 42-pixel images, a Stage 1 of three steps, 2 LOSO repetitions of 3 folds; one
seed makes 6 steps (frozen, supervised, two fits, two evaluations on their adapters). It runs into a fresh
folder with the sequential launcher, then with N steps at once (each child gets 1/N of the CPU threads, and
its own GPU), checks that both left the same ``results.csv`` and adapter files under the reproducibility
contract (:mod:`gaft.reproducibility`: a child with another thread count sums floats in another order, so
the files agree within its tolerance, not byte for byte), prints the largest difference, the two wall
times, then the speed-up. ``--smoke``: the frozen evaluation only, 1 repetition (CI).

The speed-up stays below N: the steps differ in length and a probe waits for its fit, so the last probe
may run alone; each child still pays its own start (Lightning's setup, reading the data); N children
share the caches, the memory bandwidth and the cores with whatever else runs. It comes near N for this
study because its tiny steps gain little from a second thread on their own (one step at a time leaves a core
mostly idle), and on a machine shared with other work N processes also get N shares of the CPU. The fork
server is started before either run is timed.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SIZE = 42  # 3x3 patches of the tiny ViT


def tiny_overrides(out: Path, root: Path, seeds: int, repetitions: int) -> dict:
    """The demo study's values at test size (the sizes of tests/pipelines/test_golden.py)."""
    return {
        "out": str(out),
        "data": {"traversal": str(root / "traversal"), "hazard": str(root / "hazard")},
        "backbone": {"name": "tiny", "weights": None},  # the random tiny ViT: no pretrained stand-in needed
        "seeds": seeds,
        "protocol": {"repetitions": repetitions, "seed": 0, "folds": 3},
        "report": {"draws": 200},
        "overrides": {
            "stage1": {"data": {"num_workers": 0, "batch_size": 4, "val_frac": 0.34, "size": SIZE},
                       "model": {"backbone": {"img_size": SIZE}, "preview_every_n_steps": 0},
                       "trainer": {"max_epochs": 1, "limit_train_batches": 3, "limit_val_batches": 2}},
            "probe": {"data": {"num_workers": 0, "size": SIZE, "variants": 2},
                      "model": {"backbone": {"img_size": SIZE},
                                "protocol": {"chunk": 2, "probe": {"steps": 50}, "tensorboard": False,
                                             "progress": False}}},
            "supervised": {"data": {"num_workers": 0, "size": SIZE, "variants": 2}, "backbone": {"img_size": SIZE},
                           "protocol": {"chunk": 2, "probe": {"steps": 50}, "tensorboard": False, "progress": False},
                           "tensorboard": False,
                           "trainer": {"limit_train_batches": 2, "enable_progress_bar": False}},
        },
    }  # fmt: skip


def compared_files(out: Path) -> list[Path]:
    """What every launcher must leave equal under the contract: each results.csv and adapter file, relative to
    ``out``."""
    return sorted(p.relative_to(out) for pattern in ("**/results.csv", "**/*.safetensors") for p in out.glob(pattern))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--parallel", type=int, default=2, help="steps at once (default: 2)")
    parser.add_argument("--seeds", type=int, default=1, help="Stage 1 seeds (default: 1: 6 steps)")
    parser.add_argument("--smoke", action="store_true", help="the frozen evaluation, 1 repetition: seconds (CI)")
    args = parser.parse_args()

    from rich.console import Console

    from gaft.data.synth import generate
    from gaft.pipelines.study import LocalPool, load_study, run_study, select_methods
    from gaft.reproducibility import compare_trees

    os.chdir(REPO)  # the study file's config paths are relative to the repository root
    work = Path(tempfile.mkdtemp(prefix="gaft_bench_study_"))
    try:
        root = work / "tiny"
        generate(root, preset="tiny", seed=0, workers=2, progress=False)
        # start the fork server (it imports Lightning once) before timing, so neither mode pays for it
        from gaft.pipelines.study.child import child_context

        warm = child_context().Process(target=os.getpid)
        warm.start()
        warm.join()
        cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
        times, outs = {}, {}
        for mode in ("sequential", f"--parallel {args.parallel}"):
            out = work / mode.strip("-").replace(" ", "")
            study = load_study(REPO / "configs/study/demo.yaml",
                               tiny_overrides(out, root, args.seeds, 1 if args.smoke else 2))
            if args.smoke:  # one Stage 2 step per mode; the launcher tests run the fits
                study = select_methods(study, ["frozen_rollout"])
            launcher = None if mode == "sequential" else LocalPool(args.parallel)
            start = time.perf_counter()
            outcome = run_study(study, launcher=launcher, report=False, console=Console(quiet=True))
            times[mode], outs[mode] = time.perf_counter() - start, out
            if not outcome.complete:
                raise SystemExit(f"{mode}: the study did not finish (failed: {outcome.failed}); logs in {out / 'logs'}")
            steps = len(outcome.records)
            print(f"{mode:>12}: {steps} steps in {times[mode]:6.1f} s")
        files = compared_files(outs["sequential"])
        found = compare_trees(outs[f"--parallel {args.parallel}"], outs["sequential"], files)
        print(f"files (results.csv and adapters): {found.summary()}")
        for line in found.differences:
            print(f"DIFFERENT: {line}")
        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
        print(f"machine: {cpus} CPU core(s) for this process, load average {load:.1f} at the end")
        speedup = times["sequential"] / times[f"--parallel {args.parallel}"]
        print(f"speed-up of --parallel {args.parallel}: {speedup:.2f}x")
        if not found.ok:
            raise SystemExit(1)
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
