"""Fixtures shared by the pipeline tests: the golden study, run once per test session."""

from __future__ import annotations

import sys

import pytest


@pytest.fixture(scope="session")
def golden_run(tmp_path_factory):
    """The golden study (tests/pipelines/test_golden.py), run once with the sequential launcher.

    The golden test compares it with the recorded files; the launcher tests compare ``--parallel`` and
    submitit runs of its steps with it."""
    from test_golden import run_golden_study

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(sys, "argv", ["gaft"])
        return run_golden_study(tmp_path_factory)
