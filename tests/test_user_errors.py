"""User errors are messages, not tracebacks: every command given a broken input ends with one located line.

Each case runs ``python -m gaft ...`` in its own process, as a user would, and checks the exit status, that
stderr names the file or key on one ``gaft COMMAND:`` line, and that no traceback was printed.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from synth_fixtures import tiny_dataset

from gaft.evaluation.features import save_features, synthetic_feature_table

REPO = Path(__file__).resolve().parents[1]
TINY = ["--data.size", "42", "--model.backbone.img_size", "42", "--data.num_workers", "0"]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return tiny_dataset(tmp_path_factory)


@pytest.fixture()
def files(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "a_file").write_text("x")
    (tmp_path / "empty.ckpt").write_bytes(b"")
    (tmp_path / "truncated.ckpt").write_bytes(b"PK\x03\x04\x14\x00 cut short")
    (tmp_path / "junk.safetensors").write_bytes(b"junk")
    np.save(tmp_path / "features.npy", np.zeros((3, 4)))
    (tmp_path / "features.npy").rename(tmp_path / "renamed.npz")
    return tmp_path


def gaft(*argv: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": ""}
    return subprocess.run([sys.executable, "-m", "gaft", *argv], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=300)


def _cases(tiny):
    c = REPO / "configs"
    hz, tr = str(tiny / "hazard"), str(tiny / "traversal")
    fit = ["fit", "--config", str(c / "gaft/demo.yaml"), "--data.num_workers", "0", "--trainer.max_epochs", "1"]
    frozen = ["test", "--config", str(c / "probe/demo_frozen.yaml"), *TINY]
    return {
        "fit: missing data root": ([*fit, "--data.root", "/nonexistent"], "/nonexistent/manifest.csv"),
        "fit: 0-byte checkpoint": ([*fit, "--data.root", tr, "--ckpt_path", "empty.ckpt"], "empty.ckpt"),
        "fit: truncated checkpoint": ([*fit, "--data.root", tr, "--ckpt_path", "truncated.ckpt"], "truncated.ckpt"),
        "test: missing hazard set": ([*frozen, "--data.root", "/nonexistent"], "/nonexistent/manifest.csv"),
        "test: garbage adapter file": (["test", "--config", str(c / "probe/gaft.yaml"), *TINY, "--data.root", hz,
                                        "--model.backbone.name", "tiny", "--model.adapter", "junk.safetensors",
                                        "--model.method", "gaft_qkv", "--model.run", "0"], "junk.safetensors"),
        "test: out_dir is a file": ([*frozen, "--data.root", hz, "--model.out_dir", "a_file"], "a_file"),
        "predict: out_dir is a file": (["predict", *frozen[1:], "--data.root", hz, "--model.out_dir", "a_file"],
                                       "a_file"),
        "supervised: missing hazard set": (["supervised", "--config", str(c / "baselines/demo_sup_lora_qkv.yaml"),
                                            "--data.root", "/nonexistent"], "/nonexistent/manifest.csv"),
        "loso: .npy renamed .npz": (["loso", "--features", "renamed.npz", "--out", "o"], "renamed.npz"),
        "prior: out is a file": (["prior", "--data", tr, "--out", "a_file"], "a_file"),
        "synth: out below a file": (["synth", "--out", "a_file/x", "--preset", "tiny"], "a_file/x"),
        "report: no run directory": (["report", "/nonexistent", "--out", "r"], "/nonexistent"),
        "study: missing study file": (["study", "--config", "/nonexistent.yaml"], "/nonexistent.yaml"),
        "data index: missing root": (["data", "index", "/nonexistent"], "/nonexistent"),
    }


CASES = ["fit: missing data root", "fit: 0-byte checkpoint", "fit: truncated checkpoint", "test: missing hazard set",
         "test: garbage adapter file", "test: out_dir is a file", "predict: out_dir is a file",
         "supervised: missing hazard set", "loso: .npy renamed .npz", "prior: out is a file",
         "synth: out below a file", "report: no run directory", "study: missing study file",
         "data index: missing root"]


@pytest.mark.parametrize("case", CASES)
def test_a_broken_input_is_one_located_message(case, tiny, files):
    argv, where = _cases(tiny)[case]
    done = gaft(*argv, cwd=files)
    err = done.stderr
    assert done.returncode != 0, err
    assert "Traceback" not in err and 'File "' not in err and where in err, err
    command = argv[0] if argv[0] != "data" else "data"
    assert len([line for line in err.splitlines() if line.startswith(f"gaft {command}")]) == 1, err


def test_debug_shows_the_traceback(tiny, files):
    argv, _ = _cases(tiny)["fit: missing data root"]
    done = gaft(*argv, "--debug", cwd=files)
    assert done.returncode != 0 and "Traceback" in done.stderr and "DatasetError" in done.stderr


def test_a_feature_file_that_is_fine_still_runs(files):
    table = synthetic_feature_table({"log": 5, "protrusion": 5}, normals=30, variants=1, dim=4, seed=0)
    save_features(files / "ok.npz", table)
    done = gaft("loso", "--features", "ok.npz", "--out", "fine", "--protocol.repetitions", "1", "--protocol.folds",
                "3", "--protocol.progress", "false", "--protocol.tensorboard", "false", cwd=files)
    assert done.returncode == 0, done.stderr
