"""Benchmarks cannot rot: every script in bench/ runs in its smoke mode (tiny sizes, seconds) and exits 0.

A new bench script needs a ``--smoke`` flag; this test finds it by globbing, so it is checked from the start.
All scripts run in one interpreter (tests/bench_driver.py), which imports torch and Lightning once.
The numbers printed are not checked here (they are measured on a quiet machine, see the README).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SCRIPTS = sorted(p for p in (REPO / "bench").glob("*.py") if p.name != "timing.py")  # timing.py: shared helper


def test_there_are_bench_scripts():
    assert len(SCRIPTS) >= 5


@pytest.fixture(scope="module")
def smoke_runs(tmp_path_factory) -> dict:
    """Every bench script run once with ``--smoke``, all in one subprocess (tests/bench_driver.py): torch and
    Lightning are imported once for all of them."""
    work = tmp_path_factory.mktemp("bench")
    results = work / "results.json"
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": ""}
    subprocess.run([sys.executable, str(Path(__file__).with_name("bench_driver.py")), str(results),
                    *map(str, SCRIPTS)], cwd=work, env=env, capture_output=True, text=True, timeout=900, check=True)
    return json.loads(results.read_text())


@pytest.mark.e2e
@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.name)
def test_bench_script_runs_in_smoke_mode(script, smoke_runs):
    assert "--smoke" in script.read_text(), f"{script.name} has no --smoke mode"
    done = smoke_runs[script.name]
    assert done["returncode"] == 0, f"{script.name} --smoke failed:\n{done['stdout']}\n{done['stderr']}"
    assert done["stdout"].strip(), f"{script.name} --smoke printed nothing"
