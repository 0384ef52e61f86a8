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
    backbone: dict | None = None,
    adapter_file: Path | None = None,
    run_dir: Path | None = None,
) -> Path:
    """Write one run directory; returns it. ``zero_recall_reps``: repetitions whose direction 1 has zero recall.

    ``backbone`` ({name, weights_sha256}) and ``adapter_file`` go into the summary as ``gaft test`` writes
    them; ``run_dir`` puts the run directory there instead of ``root/<name>/run<NN>``.
    """
    name = method if group is None else f"{method}_{group}_{setting}"
    path = Path(run_dir) if run_dir is not None else Path(root) / name / ("frozen" if run is None else f"run{run:02d}")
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
    if backbone is not None:
        summary["backbone"] = dict(backbone)
    if adapter_file is not None:
        summary["adapter_file"] = str(adapter_file)
    if group is not None:
        summary.update(group=group, setting=setting, table="table3")
    (path / "summary.json").write_text(json.dumps(summary, indent=2))
    return path


LEAKAGE_NOTE = "trained once per (seed, direction): later test normals were seen in training"


def build_study(root: Path) -> Path:
    """A small study with known numbers (see the module docstring and tests/evaluation/test_report.py)."""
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
    # the reading of LoRA's alpha (docs/method.md §14 D7.1): the adapter files say which scale each row used
    for setting, base in (("absolute", 0.26), ("ratio", 0.12)):
        adapter = lora_adapter_file(root / "adapters" / f"alpha_{setting}.safetensors", alpha_mode=setting)
        for run in range(2):
            write_run(root, "gaft_qkv", run, base=base, run_step=0.1, adapter_params=589_824, group="alpha",
                      setting=setting, adapter_file=adapter)
    return root


def lora_adapter_file(path: Path, r: int = 32, alpha: float = 0.5, alpha_mode: str = "absolute") -> Path:
    """A real adapter file (LoRA QKV on the tiny random ViT) with its JSON record."""
    import warnings

    from gaft.adapters import LoRAQKV
    from gaft.adapters.io import save_adapter
    from gaft.backbone import BackboneConfig

    backbone = BackboneConfig(name="tiny")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the tiny ViT's random init warns
        adapter = LoRAQKV(r=r, alpha=alpha, alpha_mode=alpha_mode).inject(backbone.build())
    path.parent.mkdir(parents=True, exist_ok=True)
    return save_adapter(path, adapter, backbone)


EVIDENCE = {  # (run) -> (L_geo frozen, L_geo adapted, r frozen, r adapted, L_KL)
    0: (0.20, 0.05, 0.10, 0.80, 0.002),
    1: (0.21, 0.07, 0.12, 0.70, 0.003),
}


def write_evidence(log_dir: Path, run: int, backbone: dict) -> Path:
    """A Stage 1 evidence file (and its figure) in ``log_dir`` with the numbers of :data:`EVIDENCE`."""
    import matplotlib.image

    from gaft.evaluation.stage1_evidence import EVIDENCE_FIGURE, EVIDENCE_FILE, FORMAT, VERSION

    geo_f, geo_a, r_f, r_a, kl = EVIDENCE[run]
    record = {
        "format": FORMAT, "version": VERSION, "frames": 12, "frames_geo": 11, "frames_kl": 12,
        "frozen": {"loss_geo": geo_f, "corr": r_f, "corr_frames": 11},
        "adapted": {"loss_geo": geo_a, "corr": r_a, "corr_frames": 11, "loss_kl": kl},
        "beta_kl": 0.05, "loss": geo_a + 0.05 * kl, "split": "validation: held-out traversal sequences",
        "adapter_weights": "best.adapter.safetensors", "epoch": 2, "global_step": 30, "seed": run,
        "backbone": dict(backbone), "random_init": backbone.get("weights") is None, "figure": EVIDENCE_FIGURE,
        "figure_frames": ["f000"], "per_frame": {"frame_id": []},
    }  # fmt: skip
    log_dir.mkdir(parents=True, exist_ok=True)
    (log_dir / EVIDENCE_FILE).write_text(json.dumps(record))
    matplotlib.image.imsave(log_dir / EVIDENCE_FIGURE, np.linspace(0, 1, 64).reshape(8, 8))
    return log_dir / EVIDENCE_FILE


def build_demo_study(root: Path) -> Path:
    """A study folder as ``gaft study`` lays it out, on a tiny random ViT: frozen and GAFT QKV+MLP (2 runs).

    ``OUT/frozen_rollout/loso``, ``OUT/gaft_qkv_mlp/run<k>/{stage1,loso}`` with adapter files recording a
    random init, Stage 1 evidence (:data:`EVIDENCE`) beside run 0's checkpoints and run 1's only in the
    study layout (its adapter path is gone); returns ``OUT``.
    """
    from gaft.adapters.io import read_adapter_record

    out = Path(root)
    backbone = None
    for run in range(2):
        stage1 = out / "gaft_qkv_mlp" / f"run{run}" / "stage1"
        adapter = lora_adapter_file(stage1 / "checkpoints" / "best.adapter.safetensors")
        record = read_adapter_record(adapter)["backbone"]
        backbone = {"name": record["name"], "weights_sha256": record["weights_sha256"]}
        write_evidence(stage1, run, record)
        listed = adapter if run == 0 else out / "moved" / "best.adapter.safetensors"
        write_run(out, "gaft_qkv_mlp", run, base=0.01, run_step=0.01, adapter_params=2_064_384, backbone=backbone,
                  adapter_file=listed, run_dir=out / "gaft_qkv_mlp" / f"run{run}" / "loso")
    write_run(out, "frozen_rollout", None, base=0.02, backbone=backbone, run_dir=out / "frozen_rollout" / "loso")
    return out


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
