"""Run directories with known numbers, in the shape ``gaft loso`` writes, for stats and report tests.

Every evaluation's F2 is ``base + run_step * run + REP_DELTA[rep] + DIR_DELTA[dir]``, so a repetition's
score (mean over directions) is ``base + run_step * run + REP_DELTA[rep]`` and a run's mean is
``base + run_step * run``; the SD over repetitions of every run is ``SD(REP_DELTA)``.
"""

from __future__ import annotations

import csv
import hashlib
import json
from pathlib import Path

import numpy as np

from gaft.evaluation.evaluations import NO_RUN, Evaluations
from gaft.evaluation.schema import RESULT_COLUMNS

REPETITIONS = 4
DIRECTIONS = ("0", "1")
SCENARIOS = ("log", "protrusion")
REP_DELTA = np.array([-0.03, -0.01, 0.01, 0.03])  # SD (ddof 1) = sqrt(0.002 / 3)
DIR_DELTA = np.array([0.02, -0.02])
PREVALENCE = 1.0 / 24.0
PROTOCOL = {
    "seed": 0,
    "repetitions": REPETITIONS,
    "folds": 5,
    "beta": 2.0,
    "normal_split_by": "frame",
    "scenarios": list(SCENARIOS),
}
N_POS, N_NEG = 60, 1380  # test positives and normals of one direction (1:23)


def split_id(seed: int, repetition: int, direction: str) -> str:
    """Short hash of a split; it depends only on the protocol seed, repetition and direction."""
    return hashlib.sha1(f"{seed}:{repetition}:{direction}".encode()).hexdigest()[:10]


def write_run(
    root: Path,
    method: str,
    run: int | None,
    base: float,
    run_step: float = 0.0,
    adapter_params: int = 0,
    recall: float = 0.5,
    precision: float = 0.5,
    inner_cv_f2: float = 0.9,
    outer_train_f2: float = 0.95,
    zero_recall_reps: tuple[int, ...] = (),
    group: str | None = None,
    setting: str | None = None,
    pooling: str | None = "rollout",
    notes: tuple[str, ...] = (),
    protocol_seed: int = 0,
    rep_delta: np.ndarray = REP_DELTA,
) -> Path:
    """Write one run directory; returns it. ``zero_recall_reps``: repetitions whose direction 1 has zero recall."""
    name = method if group is None else f"{method}_{group}_{setting}"
    path = Path(root) / name / ("frozen" if run is None else f"run{run:02d}")
    path.mkdir(parents=True, exist_ok=True)
    offset = base + run_step * (run or 0)
    rows = []
    for rep in range(REPETITIONS):
        for d, direction in enumerate(DIRECTIONS):
            f2 = offset + rep_delta[rep] + DIR_DELTA[d]
            zero = rep in zero_recall_reps and d == 1
            tp = 0 if zero else round(recall * N_POS)
            fp = round(tp * (1 - precision) / precision) if tp else 3
            rows.append(
                {
                    "repetition": rep,
                    "direction": direction,
                    "heldout_scenario": SCENARIOS[d],
                    "split_id": split_id(protocol_seed, rep, direction),
                    "threshold": 0.5,
                    "tp": tp,
                    "fp": fp,
                    "fn": N_POS - tp,
                    "tn": N_NEG - fp,
                    "f2": f"{f2:.10f}",
                    "recall": 0.0 if zero else recall,
                    "precision": 0.0 if zero else precision,
                    "inner_cv_f2": inner_cv_f2,
                    "outer_train_f2": outer_train_f2,
                    "predicted_positive_rate": (tp + fp) / (N_POS + N_NEG),
                    "zero_recall": int(zero),
                }
            )
    with (path / "results.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=RESULT_COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    summary = {
        "method": method,
        "run": run,
        "adapter_params": adapter_params,
        "pooling": pooling,
        "protocol": dict(PROTOCOL, seed=protocol_seed),
        "repetitions_done": REPETITIONS,
        "counts": {"test_positive": N_POS, "test_normal": N_NEG},
        "metrics": {},
        "zero_recall_rate": float(np.mean([r["zero_recall"] for r in rows])),
        "references": {
            "prevalence": PREVALENCE,
            "stratified_random_f2": PREVALENCE,
            "always_hazard_f2": 5 * PREVALENCE / (4 * PREVALENCE + 1),
        },
        "notes": list(notes),
    }
    if group is not None:
        summary.update(group=group, setting=setting, table="table3")
    (path / "summary.json").write_text(json.dumps(summary, indent=2))
    return path


LEAKAGE_NOTE = "trained once per (seed, direction): later test normals were seen in training"


def build_study(root: Path) -> Path:
    """A small study with known numbers (see the module docstring and tests/test_report.py)."""
    root = Path(root)
    for run in range(3):
        write_run(
            root, "gaft_qkv_mlp", run, base=0.30, run_step=0.05, adapter_params=2_064_384, recall=0.36, precision=0.75
        )
        write_run(root, "gaft_qkv", run, base=0.25, run_step=0.02, adapter_params=589_824, recall=0.24, precision=0.68)
        write_run(
            root,
            "sup_lora_qkv_mlp",
            run,
            base=0.05,
            run_step=-0.01,
            adapter_params=2_064_384,
            recall=0.012,
            precision=0.12,
            inner_cv_f2=0.95,
            outer_train_f2=0.99,
            zero_recall_reps=(0, 1, 2),
            notes=(LEAKAGE_NOTE,),
        )
    # VPT only has two runs: pairing it with three GAFT runs must be refused and reported
    for run in range(2):
        write_run(root, "vpt_deep", run, base=0.04, adapter_params=46_080, recall=0.012, precision=0.086)
    write_run(
        root,
        "frozen_rollout",
        None,
        base=0.06,
        adapter_params=0,
        recall=0.05,
        precision=0.65,
        rep_delta=np.array([-0.02, 0.0, 0.0, 0.02]),
    )
    write_run(root, "frozen_cls", None, base=0.01, pooling="cls")
    write_run(root, "frozen_mean", None, base=0.055, pooling="mean")
    for setting, base in (("0.001", 0.06), ("0.05", 0.26)):
        for run in range(2):
            write_run(
                root, "gaft_qkv", run, base=base, run_step=0.1, adapter_params=589_824, group="beta_kl", setting=setting
            )
    return root


def evaluations(rows: list[tuple]) -> Evaluations:
    """An :class:`Evaluations` from (label, run, repetition, direction, split_id, f2) tuples; run None = no runs."""
    label, run, rep, direction, split, f2 = zip(*rows)
    n = len(rows)
    return Evaluations(
        label=np.array(label, dtype=str),
        run=np.array([NO_RUN if r is None else r for r in run], dtype=np.int64),
        repetition=np.array(rep, dtype=np.int64),
        direction=np.array(direction, dtype=str),
        heldout_scenario=np.array(direction, dtype=str),
        split_id=np.array(split, dtype=str),
        metrics={"f2": np.array(f2, dtype=np.float64)},
        source=np.zeros(n, dtype=np.int64),
    )
