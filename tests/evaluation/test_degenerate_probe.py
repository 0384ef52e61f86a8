"""A deployable probe no better than always-hazard on held-out scenarios is named, not silently deployed."""

from __future__ import annotations

import pytest

from gaft.evaluation.deploy_probe import degenerate_probe
from gaft.evaluation.metrics import always_positive_fbeta


def test_a_probe_at_or_below_always_hazard_is_degenerate_and_says_both_f2():
    always = float(always_positive_fbeta(0.04, 2.0))
    out = degenerate_probe(0.0, 0.04, 2.0)
    assert out["always_hazard_f2"] == pytest.approx(always)
    assert "no better than always-hazard" in out["degenerate"]
    assert "F2 0.0000" in out["degenerate"] and f"{always:.4f}" in out["degenerate"]
    assert "degenerate" in degenerate_probe(always, 0.04, 2.0)  # equal is no better


def test_a_probe_above_always_hazard_is_not():
    out = degenerate_probe(0.6, 0.04, 2.0)
    assert set(out) == {"always_hazard_f2"}
