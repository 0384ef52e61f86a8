"""Benchmarks cannot rot: every script in bench/ runs in its smoke mode (tiny sizes, seconds) and exits 0.

A new bench script needs a ``--smoke`` flag; this test finds it by globbing, so it is checked from the start.
The numbers printed are not checked here (they are measured on a quiet machine, see the README).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SCRIPTS = sorted(p for p in (REPO / "bench").glob("*.py") if p.name != "timing.py")  # timing.py: shared helper


def test_there_are_bench_scripts():
    assert len(SCRIPTS) >= 5


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.name)
def test_bench_script_runs_in_smoke_mode(script, tmp_path):
    assert "--smoke" in script.read_text(), f"{script.name} has no --smoke mode"
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": ""}
    done = subprocess.run([sys.executable, str(script), "--smoke"], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, f"{script.name} --smoke failed:\n{done.stdout[-2000:]}\n{done.stderr[-3000:]}"
    assert done.stdout.strip(), f"{script.name} --smoke printed nothing"
