"""Golden test: a tiny version of the demo study gives the same results and report tables as recorded.

The files under ``tests/pipelines/golden/`` were written by this test (``GAFT_WRITE_GOLDEN=1 pytest
tests/pipelines/test_golden.py``) before the architecture change of the modules, pipelines and commands; a
refactoring that changes no result leaves them valid. Every ``results.csv`` of the study (frozen,
supervised, two GAFT entries) and the report's table CSVs are compared cell by cell: text and integers
exactly, floats within 1e-9 (the same machine kind gives the same bits; the tolerance only absorbs
formatting).
"""

from __future__ import annotations

import csv
import os
import shutil
from pathlib import Path

import pytest
import yaml
from synth_fixtures import tiny_dataset

from gaft.cli import main

REPO = Path(__file__).resolve().parents[2]
GOLDEN = Path(__file__).resolve().parent / "golden"
SIZE = 42  # 3x3 patches of the tiny ViT
TABLES = ("table1.csv", "table2.csv", "table3.csv", "paired.csv")

pytestmark = pytest.mark.usefixtures("plain_argv")


def golden_study(out: Path, root: Path) -> dict:
    """The demo study's four methods (frozen, supervised, GAFT QKV, GAFT QKV+MLP) at test size: 1 seed, 2 reps."""
    return {
        "name": "golden",
        "out": str(out),
        "data": {"traversal": str(root / "traversal"), "hazard": str(root / "hazard")},
        "backbone": {"name": "tiny", "weights": None},
        "seeds": [0],
        "protocol": {"repetitions": 2, "seed": 0, "folds": 3},
        "report": {"reference": "gaft_qkv_mlp", "draws": 200, "seed": 0},
        "overrides": {
            "stage1": {"data": {"num_workers": 0, "batch_size": 4, "val_frac": 0.34, "size": SIZE},
                       "model": {"backbone": {"img_size": SIZE}, "preview_every_n_steps": 0},
                       "trainer": {"max_epochs": 1, "limit_train_batches": 3, "limit_val_batches": 2}},
            "probe": {"data": {"num_workers": 0, "size": SIZE, "variants": 2},
                      "model": {"backbone": {"img_size": SIZE},
                                "protocol": {"chunk": 2, "probe": {"steps": 50}, "tensorboard": False,
                                             "progress": False}},
                      "trainer": {"accelerator": "cpu"}},
            "supervised": {"data": {"num_workers": 0, "size": SIZE, "variants": 2}, "backbone": {"img_size": SIZE},
                           "protocol": {"chunk": 2, "probe": {"steps": 50}, "tensorboard": False, "progress": False},
                           "tensorboard": False, "retrain_every_repetition": False,
                           "trainer": {"max_epochs": 1, "limit_train_batches": 2, "enable_progress_bar": False}},
        },
        "methods": [
            {"name": "frozen_rollout", "kind": "frozen", "probe": str(REPO / "configs/probe/frozen_rollout.yaml")},
            {"name": "sup_lora_qkv", "kind": "supervised",
             "config": str(REPO / "configs/baselines/demo_sup_lora_qkv.yaml")},
            {"name": "gaft_qkv", "kind": "gaft", "probe": str(REPO / "configs/probe/gaft.yaml"),
             "stage1": [str(REPO / "configs/gaft/demo.yaml"), str(REPO / "configs/gaft/demo_qkv.yaml")]},
            {"name": "gaft_qkv_mlp", "kind": "gaft", "probe": str(REPO / "configs/probe/gaft.yaml"),
             "stage1": [str(REPO / "configs/gaft/demo.yaml")]},
        ],
    }  # fmt: skip


RESULTS = {
    "frozen_rollout": "frozen_rollout/loso/results.csv",
    "sup_lora_qkv": "sup_lora_qkv/run0/results.csv",
    "gaft_qkv": "gaft_qkv/run0/loso/results.csv",
    "gaft_qkv_mlp": "gaft_qkv_mlp/run0/loso/results.csv",
}


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as handle:
        return list(csv.DictReader(handle))


def _same_cell(a: str, b: str) -> bool:
    if a == b:
        return True
    try:
        return abs(float(a) - float(b)) <= 1e-9 * max(1.0, abs(float(b)))
    except ValueError:
        return False


def _compare(produced: Path, recorded: Path) -> list[str]:
    """Cells of the recorded columns; columns added since the recording (event level) are allowed after them."""
    got, want = _rows(produced), _rows(recorded)
    if len(got) != len(want):
        return [f"{produced.name}: {len(got)} rows, recorded {len(want)}"]
    problems = []
    for i, (g, w) in enumerate(zip(got, want)):
        if list(g)[: len(w)] != list(w):
            problems.append(f"{produced}: columns {list(g)} do not begin with the recorded {list(w)}")
            break
        problems += [f"{produced}, row {i + 1}, {k}: {g[k]!r} != recorded {w[k]!r}" for k in w
                     if not _same_cell(g[k], w[k])]
    return problems


def test_demo_study_matches_the_recorded_results(tmp_path_factory):
    root = tiny_dataset(tmp_path_factory)
    work = tmp_path_factory.mktemp("golden")
    out = work / "study"
    file = work / "golden.yaml"
    file.write_text(yaml.safe_dump(golden_study(out, root)))
    cwd = os.getcwd()
    os.chdir(work)  # configs write their defaults (runs/...) relative to the working folder
    try:
        assert main(["study", "--config", str(file)]) == 0
    finally:
        os.chdir(cwd)
    produced = {f"{name}.results.csv": out / rel for name, rel in RESULTS.items()}
    produced.update({name: out / "report" / name for name in TABLES})
    if os.environ.get("GAFT_WRITE_GOLDEN"):
        GOLDEN.mkdir(parents=True, exist_ok=True)
        for name, path in produced.items():
            shutil.copyfile(path, GOLDEN / name)
        pytest.skip(f"golden files written to {GOLDEN}")
    problems = []
    for name, path in produced.items():
        problems += _compare(path, GOLDEN / name)
    assert not problems, "\n".join(problems[:20])
