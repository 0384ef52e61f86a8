"""Threshold rules of the deployable probe: scale-consistent default, false-alarm budget (hand-counted), records."""

from __future__ import annotations

import numpy as np
import pytest

from gaft.evaluation.deploy_probe import ThresholdScaleWarning, fit_deployable_probe
from gaft.evaluation.features import synthetic_feature_table
from gaft.evaluation.protocol import ProtocolConfig
from gaft.evaluation.thresholds import ThresholdRuleError, false_alarm_rule, measured, onset_rates
from gaft.heads.probe import ProbeConfig

pytestmark = pytest.mark.usefixtures("one_thread")

CFG = ProtocolConfig(folds=5, probe=ProbeConfig(steps=100))

# Two normal sequences and one failure sequence, in time order. Hand-counted alarm onsets (1/1) on the ten
# normal frames: at 0.95 → 1 (B), 0.9 → 2 (A, B), 0.85 → 3 (A twice: frames 1 and 4), 0.8 / 0.7 → 3,
# 0.6 → 4, 0.5 → 4, 0.4 → 3 (B is one run), 0.3 → 3, 0.2 → 2 (A one run from frame 1), 0.1 → 2.
SCORES = np.array([0.1, 0.9, 0.2, 0.8, 0.85, 0.3,  0.5, 0.95, 0.4, 0.6,  0.7, 0.99])
LABEL = np.array([0, 0, 0, 0, 0, 0,  0, 0, 0, 0,  1, 1])
SEQUENCE = np.array(["A"] * 6 + ["B"] * 4 + ["P"] * 2)


def test_onset_counts_equal_the_hand_count():
    normal = LABEL == 0
    cuts = np.array([0.95, 0.9, 0.85, 0.8, 0.6, 0.5, 0.4, 0.3, 0.2, 0.1])
    rates = onset_rates(SCORES[normal], SEQUENCE[normal], cuts, (1, 1))
    np.testing.assert_array_equal(rates / 100.0, [1, 2, 3, 3, 4, 4, 3, 3, 2, 2])  # 10 frames: 100 per onset per 1k


def test_false_alarm_budget_takes_the_lowest_cut_from_which_every_higher_one_keeps_it():
    # at most 2 onsets in 10 normal frames (200 per 1k): 0.2 and 0.1 meet it too, but 0.3 … 0.85 do not, so a
    # small upward drift from 0.2 would break the budget; the rule takes 0.9
    assert false_alarm_rule(SCORES, LABEL, SEQUENCE, 200.0, (1, 1)) == 0.9
    assert false_alarm_rule(SCORES, LABEL, SEQUENCE, 100.0, (1, 1)) == 0.95
    # no false alarm at all: the lowest candidate above every normal score, the positive's 0.99
    assert false_alarm_rule(SCORES, LABEL, SEQUENCE, 0.0, (1, 1)) == 0.99
    # without a positive above the normals: just above the highest score
    assert false_alarm_rule(SCORES[:10], LABEL[:10], SEQUENCE[:10], 0.0, (1, 1)) == np.nextafter(0.95, 1)
    # 2/3: at 0.8 A alarms at frames 3-5 (one onset), B never has 2 of 3 above; at 0.6 B alarms at frame 3
    # (window 0.95, 0.4, 0.6) and A still once: 2 onsets > 1. The cut is the positive's 0.7, same counts as 0.8
    assert false_alarm_rule(SCORES, LABEL, SEQUENCE, 100.0, (2, 3)) == 0.7


def test_measured_reports_event_recall_lead_and_false_alarms_at_the_cut():
    m = measured(SCORES, LABEL, SEQUENCE, 0.9, beta=2.0, alarm=(1, 1))
    assert m["false_alarms"] == 2 and m["normal_frames"] == 10 and m["false_alarms_per_1k"] == 200.0
    assert m["events"] == 1 and m["event_recall"] == 1.0
    assert m["mean_lead_frames"] == 0.0  # first alarm (0.99) on the last pre-intervention frame
    assert m["normal_alarm_rate"] == pytest.approx(0.2)  # 0.9 and 0.95 of ten normal frames
    m = measured(SCORES, LABEL, SEQUENCE, 0.7, beta=2.0, alarm=(1, 1))
    assert m["mean_lead_frames"] == 1.0


def test_false_alarm_rule_refuses_what_it_cannot_count():
    with pytest.raises(ThresholdRuleError, match="finite number >= 0"):
        false_alarm_rule(SCORES, LABEL, SEQUENCE, -1.0)
    with pytest.raises(ThresholdRuleError, match="no normal frame"):
        false_alarm_rule(SCORES[10:], LABEL[10:], SEQUENCE[10:], 1.0)


def _table(signal: str):
    return synthetic_feature_table({"log": 30, "protrusion": 30}, normals=300, variants=3, dim=16, signal=signal,
                                   strength=3.0, normal_sequences=30, seed=1)


FRESH_NORMALS = np.random.default_rng(99).normal(size=(5000, 16)).astype(np.float32)  # same law as the normals


@pytest.mark.parametrize("signal", ["shared", "scenario"])
def test_default_cv_rule_predicts_the_deployed_alarm_rate_on_new_normal_frames(signal):
    fitted = fit_deployable_probe(_table(signal), CFG)
    assert fitted.threshold_by == "cv" and fitted.threshold_rule["scores"] == "grouped out-of-fold scores (cv)"
    predicted = fitted.estimate["normal_alarm_rate"]
    deployed = float(np.mean(fitted.alarms(FRESH_NORMALS)))  # the final probe, as the bundle scores
    # 300 held-out normals: binomial SE ≈ 0.02; the fold probes saw 4/5 of the rows the final one saw
    assert abs(deployed - predicted) <= 0.06, (predicted, deployed)
    assert 0.5 <= fitted.estimate["scale_ratio"] <= 2.0 and "warning" not in fitted.threshold_rule


def test_loso_rule_warns_and_can_put_the_cut_where_every_frame_alarms():
    table = _table("scenario")  # each scenario along its own direction: a probe of one scenario misjudges the other
    with pytest.warns(ThresholdScaleWarning, match="another scale"):
        loso = fit_deployable_probe(table, CFG, "loso")
    assert "another scale" in loso.threshold_rule["warning"]
    assert float(np.mean(loso.alarms(FRESH_NORMALS))) > 0.9  # the demo's failure: always in alarm
    cv = fit_deployable_probe(table, CFG, "cv")
    assert float(np.mean(cv.alarms(FRESH_NORMALS))) < 0.3


def test_false_alarm_rule_on_a_table_records_rule_target_and_measurement():
    table = _table("shared")
    fitted = fit_deployable_probe(table, CFG, "false_alarms", false_alarms_per_1k=20.0, alarm="2/3")
    rule = fitted.threshold_rule
    assert rule["rule"] == "false_alarms" and rule["target"] == {"false_alarms_per_1k": 20.0, "alarm": "2/3"}
    assert rule["measured"]["false_alarms_per_1k"] <= 20.0
    assert rule["measured"]["normal_frames"] == 300 and rule["measured"]["events"] > 0
    # the chosen cut is the rule applied to the recorded held-out scores
    rows, scores = fitted.held_out["rows"], fitted.held_out["scores"]
    assert fitted.threshold == false_alarm_rule(scores, table.label[rows], table.sequence[rows], 20.0, (2, 3))
    with pytest.raises(ValueError, match="false_alarms_per_1k"):
        fit_deployable_probe(table, CFG, "false_alarms")
