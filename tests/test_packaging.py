"""A non-editable install works: the wheel carries the config files, and commands find them by name.

The wheel is built from a copy of the sources (nothing is written into the checkout), installed without its
dependencies into a folder of its own, and run from an empty working folder, where ``configs/...`` exists
only inside the installed package.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Path:
    """The wheel of a copy of the sources, installed into a folder of its own; returns that folder."""
    pytest.importorskip("setuptools", reason="building the wheel needs setuptools in the environment")
    work = tmp_path_factory.mktemp("wheel")
    source = work / "source"
    source.mkdir()
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "configs")  # gaft/configs is the link, copied below
    shutil.copytree(REPO / "gaft", source / "gaft", ignore=ignore)
    shutil.copytree(REPO / "configs", source / "configs")
    os.symlink("../configs", source / "gaft" / "configs")
    for name in ("pyproject.toml", "README.md"):
        shutil.copyfile(REPO / name, source / name)
    wheels = work / "dist"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation",
                    "--wheel-dir", str(wheels), str(source)], check=True, capture_output=True)
    (wheel,) = wheels.glob("gaft-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert "gaft/configs/probe/gaft.yaml" in names and "gaft/configs/study/demo.yaml" in names, names[:20]
    target = work / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--target", str(target),
                    str(wheel)], check=True, capture_output=True)
    return target


def _gaft(target: Path, cwd: Path, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(target), "OMP_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": ""}
    code = "import sys, gaft.cli; print('gaft from', gaft.cli.__file__, file=sys.stderr); sys.exit(gaft.cli.main())"
    return subprocess.run([sys.executable, "-c", code, *args], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=300)


@pytest.mark.e2e
def test_an_installed_gaft_finds_its_configs_by_name(installed, tmp_path):
    probe = _gaft(installed, tmp_path, "probe", "fit", "--config", "configs/probe/gaft.yaml", "--print_config")
    assert f"gaft from {installed}" in probe.stderr  # the installed copy ran, not the checkout
    assert probe.returncode == 0, probe.stderr
    assert "variants: 20" in probe.stdout and "crop: 448" in probe.stdout  # the values of configs/probe/gaft.yaml
    study = _gaft(installed, tmp_path, "study", "--config", "configs/study/demo.yaml", "--dry_run")
    assert study.returncode == 0, study.stderr
    assert str(installed / "gaft" / "configs" / "probe" / "gaft.yaml") in study.stdout
    missing = _gaft(installed, tmp_path, "probe", "fit", "--config", "configs/probe/nothing.yaml")
    assert missing.returncode == 2 and "configs/probe/nothing.yaml" in missing.stderr
    assert not any(tmp_path.iterdir())  # nothing written where it ran
