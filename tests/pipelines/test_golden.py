"""Golden test: a tiny version of the demo study gives the recorded results and report tables, within the
reproducibility contract.

The files under ``tests/pipelines/golden/`` were written by this test (``GAFT_WRITE_GOLDEN=1 pytest
tests/pipelines/test_golden.py``) on a 2-core Intel Xeon before the architecture change of the modules,
pipelines and commands; a refactoring that changes no result leaves them valid. Every ``results.csv`` of the
study (frozen, supervised, two GAFT entries) and the report's table CSVs are compared cell by cell under the
contract of :mod:`gaft.reproducibility`: counts, labels, scenario names and split ids exactly (this study's
thresholds lie far from every held-out score, so no count sits on a near-tie), floats (thresholds, means,
interval ends) within ``RESULTS_RTOL`` — another CPU or thread count moves the trained runs' thresholds by
about 1e-4 relative (docs/method.md §15). ``make test`` runs this test a second time with one thread and
PyTorch's non-vectorised kernels.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest
import yaml
from synth_fixtures import tiny_dataset

from gaft.cli import main
from gaft.reproducibility import Comparison, compare_csv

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


def run_golden_study(tmp_path_factory) -> Path:
    """The golden study run once into a fresh folder; returns its output folder."""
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
    return out


@pytest.mark.e2e
@pytest.mark.numerics
def test_demo_study_matches_the_recorded_results(golden_run):
    out = golden_run
    produced = {f"{name}.results.csv": out / rel for name, rel in RESULTS.items()}
    produced.update({name: out / "report" / name for name in TABLES})
    if os.environ.get("GAFT_WRITE_GOLDEN"):
        GOLDEN.mkdir(parents=True, exist_ok=True)
        for name, path in produced.items():
            shutil.copyfile(path, GOLDEN / name)
        pytest.skip(f"golden files written to {GOLDEN}")
    found, problems = Comparison(), []
    for name, path in produced.items():
        problems += compare_csv(path, GOLDEN / name, found)
    print(f"golden: largest relative difference {found.largest:.3g} ({found.largest_at})")
    assert not problems, "\n".join(problems[:20])
