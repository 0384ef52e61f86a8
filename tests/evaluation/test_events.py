"""Event-level evaluation: the k-of-n alarm, per-sequence outcomes, false alarms, and the LOSO event columns."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from gaft.evaluation.chunk import evaluate_chunk
from gaft.evaluation.events import (
    AlarmRuleError,
    StreamingAlarm,
    alarm_onsets,
    evaluate_events,
    parse_alarm,
    sequence_codes,
    temporal_alarm,
    time_order,
)
from gaft.evaluation.features import FeatureTable, synthetic_feature_table
from gaft.evaluation.protocol import ProtocolConfig, ProtocolError, run_protocol
from gaft.evaluation.schema import EVENT_COLUMNS, RESULT_COLUMNS, read_results
from gaft.evaluation.splits import LosoSplitter
from gaft.heads.probe import ProbeConfig

pytestmark = pytest.mark.usefixtures("one_thread")


def bits(text: str) -> np.ndarray:
    return np.array([c == "1" for c in text.replace(" ", "")], dtype=bool)


# the alarm rule ---------------------------------------------------------------------------------


def test_parse_alarm_reads_k_of_n_and_names_what_is_expected():
    assert parse_alarm("1/1") == (1, 1)
    assert parse_alarm(" 3 / 5 ") == (3, 5)
    assert parse_alarm((2, 4)) == (2, 4)
    with pytest.raises(AlarmRuleError, match=r"'k/n'.*got '3-5'"):
        parse_alarm("3-5")
    with pytest.raises(AlarmRuleError, match=r"1 <= k <= n, got 4/3"):
        parse_alarm("4/3")
    with pytest.raises(AlarmRuleError, match=r"got 0/2"):
        parse_alarm("0/2")


def test_temporal_alarm_on_a_hand_made_sequence():
    above = bits("0110 1001 1100")
    assert np.array_equal(temporal_alarm(above, 1, 1), above)
    # 2 of the last 3: windows ending at each frame
    assert np.array_equal(temporal_alarm(above, 2, 3), bits("0011 1000 1110"))
    assert np.array_equal(temporal_alarm(above, 3, 3), bits("0000 0000 0100"))
    assert np.array_equal(temporal_alarm(above, 2, 5), bits("0011 1111 1111"))
    # at the start of a sequence the window holds the frames seen so far
    assert np.array_equal(temporal_alarm(bits("11"), 2, 5), bits("01"))


def test_temporal_alarm_window_restarts_with_each_sequence():
    above = bits("011 100")
    group = np.array(["a", "a", "a", "b", "b", "b"])
    assert np.array_equal(temporal_alarm(above, 2, 3), bits("001 110"))
    assert np.array_equal(temporal_alarm(above, 2, 3, group), bits("001 000"))


@pytest.mark.parametrize("rule", [(1, 1), (2, 3), (3, 5), (4, 4)])
def test_streaming_alarm_equals_the_whole_stream_in_any_batches(rule):
    rng = np.random.default_rng(rule[1])
    above = rng.random(300) < 0.4
    group = np.repeat(np.array(["s0", "s1", "s2", "s3", "s4"]), [50, 3, 120, 1, 126])
    whole = temporal_alarm(above, *rule, group)
    cuts = np.sort(rng.choice(np.arange(1, 300), size=40, replace=False))
    stream = StreamingAlarm(*rule)
    parts = [stream(a, g) for a, g in zip(np.split(above, cuts), np.split(group, cuts))]
    assert np.array_equal(np.concatenate(parts), whole)
    plain = StreamingAlarm(*rule)
    assert np.array_equal(np.concatenate([plain(a) for a in np.split(above, cuts)]), temporal_alarm(above, *rule))


def test_alarm_onsets_are_rising_edges_inside_each_sequence():
    alarm = bits("0111 0011 1100")
    assert np.array_equal(alarm_onsets(alarm), bits("0100 0010 0000"))
    group = np.repeat([0, 1, 2], 4)
    # a sequence that starts in alarm starts with an onset
    assert np.array_equal(alarm_onsets(alarm, group), bits("0100 0010 1000"))


def test_time_order_groups_sequences_and_sorts_by_timestamp():
    sequence = np.array(["b", "a", "b", "a", "", ""])
    stamp = np.array([2.0, 9.0, 1.0, 3.0, 0.0, 0.0])
    order, code = time_order(sequence, stamp)
    assert order.tolist() == [3, 1, 2, 0, 4, 5]  # a by time, b by time, then each empty name alone
    assert len(np.unique(code)) == 4
    assert time_order(sequence)[0].tolist() == [1, 3, 0, 2, 4, 5]  # input order inside a sequence
    codes = sequence_codes(np.array(["x", "", "x", ""]))
    assert codes[0] == codes[2] and len({*codes.tolist()}) == 3


# per-sequence outcomes --------------------------------------------------------------------------


def _hand_set():
    """Two failure sequences, two normal sequences; 10 fps timestamps (shuffled rows)."""
    rows = []
    # run1: 3 normal-labelled approach frames, then 5 positives; above at positions 4 and 5 → lead 7 - 4 = 3
    for i, (lab, up) in enumerate(zip("00011111", "00001100")):
        rows.append(("run1", int(lab), up == "1", 100.0 + 0.1 * i))
    # run2: 4 positives, never above; a frame after the last positive is above but not evaluated
    for i, (lab, up) in enumerate(zip("11110", "00001")):
        rows.append(("run2", int(lab), up == "1", 200.0 + 0.1 * i))
    # normal n1: 10 frames, alarm on 3 consecutive frames and on 1 more → 2 onsets, 4 frames in alarm
    for i, up in enumerate("0111000100"):
        rows.append(("n1", 0, up == "1", 300.0 + 0.1 * i))
    # normal n2: 5 frames, starts in alarm → 1 onset
    for i, up in enumerate("10000"):
        rows.append(("n2", 0, up == "1", 400.0 + 0.1 * i))
    rng = np.random.default_rng(0)
    rows = [rows[i] for i in rng.permutation(len(rows))]
    seq, lab, up, ts = (np.array(c) for c in zip(*rows))
    return up.astype(bool), lab.astype(int), seq.astype(str), ts.astype(float)


def test_event_outcomes_on_hand_made_sequences():
    up, lab, seq, ts = _hand_set()
    r = evaluate_events(up, lab, seq, ts, k=1, n=1)
    assert (r.events, r.detected, r.event_recall) == (2, 1, 0.5)
    by = {o.sequence: o for o in r.outcomes}
    run1, run2 = by["run1"], by["run2"]
    assert (run1.detected, run1.first_alarm, run1.last_pre_intervention, run1.lead_frames) == (True, 4, 7, 3)
    assert run1.lead_seconds == pytest.approx(0.3)
    assert (run1.frames, run1.positives) == (8, 5)
    assert (run2.detected, run2.lead_frames, run2.lead_seconds, run2.frames) == (False, None, None, 4)
    assert r.mean_lead_frames == 3.0 and r.mean_lead_seconds == pytest.approx(0.3)
    # false alarms are onsets: 2 on n1, 1 on n2 — not the 5 frames in alarm
    assert (r.normal_sequences, r.normal_frames, r.false_alarms) == (2, 15, 3)
    assert r.false_alarms_per_1k == pytest.approx(200.0)
    assert r.alarm_frame_rate == pytest.approx(5 / 15)
    # 15 frames at 10 fps are 1.5 s: 3 onsets in 1.5 s = 120 per minute
    assert r.normal_seconds == pytest.approx(1.5)
    assert r.false_alarms_per_minute == pytest.approx(120.0)


def test_earlier_alarm_in_the_approach_counts_and_k_of_n_delays_it():
    up, lab, seq, ts = _hand_set()
    up = up.copy()
    up[(seq == "run1") & np.isclose(ts, 100.0)] = True  # an alarm on the first approach frame
    r1 = evaluate_events(up, lab, seq, ts, 1, 1)
    assert {o.sequence: o.lead_frames for o in r1.outcomes}["run1"] == 7
    # 2 of 2: run1 needs two consecutive frames above (positions 4, 5) → first alarm at 5, lead 2;
    # n1's three-frame stretch gives one onset, its single frame none; n2 none
    r2 = evaluate_events(up, lab, seq, ts, 2, 2)
    assert {o.sequence: o.lead_frames for o in r2.outcomes}["run1"] == 2
    assert r2.false_alarms == 1 and r2.event_recall == 0.5


def test_without_timestamps_frames_keep_input_order_and_seconds_are_nan():
    above = bits("0010 0000 0110")
    label = np.array([1, 1, 1, 1, 0, 0, 0, 0, 0, 0, 0, 0])
    seq = np.array(["r"] * 4 + ["n"] * 8)
    r = evaluate_events(above, label, seq)
    assert (r.events, r.detected, r.outcomes[0].lead_frames) == (1, 1, 1)
    assert math.isnan(r.mean_lead_seconds) and math.isnan(r.false_alarms_per_minute)
    assert r.false_alarms == 1 and r.false_alarms_per_1k == pytest.approx(125.0)
    d = r.to_dict()
    assert d["false_alarms_per_minute"] is None and json.dumps(d)


def test_single_frame_normal_sequences_last_the_median_interval():
    # n1: frames 0.5 s apart (3 frames → 1.5 s); n2: one frame → the pooled median 0.5 s
    seq = np.array(["n1", "n1", "n1", "n2"])
    ts = np.array([10.0, 10.5, 11.0, 50.0])
    r = evaluate_events(bits("0101"), np.zeros(4, int), seq, ts)
    assert r.normal_seconds == pytest.approx(2.0)
    assert r.false_alarms == 2 and r.false_alarms_per_minute == pytest.approx(60.0)


def test_no_failure_sequence_gives_nan_recall():
    r = evaluate_events(bits("000"), np.zeros(3, int), np.array(["a", "a", "b"]))
    assert r.events == 0 and math.isnan(r.event_recall) and r.false_alarms == 0


def test_event_outcomes_do_not_depend_on_row_order():
    up, lab, seq, ts = _hand_set()
    perm = np.random.default_rng(5).permutation(len(up))
    a = evaluate_events(up, lab, seq, ts, 2, 3).to_dict()
    b = evaluate_events(up[perm], lab[perm], seq[perm], ts[perm], 2, 3).to_dict()
    assert a == b


# LOSO event columns -----------------------------------------------------------------------------

FAST = ProbeConfig(steps=150)


def _sequenced(signal: str = "shared", strength: float = 8.0, run_length: int = 4, normal_runs: int = 8,
               seed: int = 0) -> FeatureTable:
    """Planted-signal features with sequences: positives in runs of ``run_length`` frames (the last one shorter)."""
    base = synthetic_feature_table(positives={"log": 14, "protrusion": 10}, normals=96, variants=2, dim=24,
                                   signal=signal, strength=strength, seed=seed)
    orig = ~base.is_augmented
    seq = np.empty(len(base), dtype=object)
    for name in ("log", "protrusion"):
        rows = np.flatnonzero(orig & (base.scenario == name))
        seq[rows] = [f"{name}-run{i // run_length}" for i in range(len(rows))]
    normal = np.flatnonzero(base.label == 0)
    seq[normal] = [f"trav{(i * normal_runs) // len(normal)}" for i in range(len(normal))]
    index = {fid: i for i, fid in enumerate(base.frame_id)}
    aug = np.flatnonzero(base.is_augmented)
    seq[aug] = seq[[index[s] for s in base.source[aug]]]
    return FeatureTable(features=base.features, label=base.label, scenario=base.scenario, source=base.source,
                        is_augmented=base.is_augmented, frame_id=base.frame_id, sequence=seq.astype(str),
                        meta={"method": "planted"})


def _config(**kw) -> ProtocolConfig:
    return ProtocolConfig(repetitions=2, folds=3, chunk=2, probe=FAST, progress=False, tensorboard=False, **kw)


def test_loso_event_columns_on_a_strong_planted_signal(tmp_path):
    # every positive is far from every normal: each held-out run is alarmed from its first frame
    table = _sequenced(strength=12.0)
    summary = run_protocol(table, tmp_path, _config())
    rows = read_results(tmp_path / "results.csv")
    assert tuple(rows[0]) == RESULT_COLUMNS and set(EVENT_COLUMNS) <= set(rows[0])
    lengths = {"log": [4, 4, 4, 2], "protrusion": [4, 4, 2]}  # runs of 4 frames; 14 and 10 positives
    for row in rows:
        assert row["tp"] + row["fn"] == sum(lengths[row["heldout_scenario"]])
        assert row["fn"] == 0 and row["fp"] == 0
        assert row["events"] == len(lengths[row["heldout_scenario"]])
        assert row["event_recall"] == 1.0
        assert row["mean_lead_frames"] == pytest.approx(np.mean(lengths[row["heldout_scenario"]]) - 1)
        assert row["false_alarms"] == 0 and row["false_alarms_per_1k"] == 0.0
    assert summary["metrics"]["event_recall"] == {"mean": 1.0, "sd": 0.0}
    assert any("event level" in n for n in summary["notes"])


def test_loso_event_columns_match_a_direct_count_on_the_test_scores():
    table = _sequenced(signal="shared", strength=1.5, seed=3)
    splitter = LosoSplitter(table, seed=0, folds=3)
    splits = [sp for r in range(2) for sp in splitter.splits(r)]
    out = evaluate_chunk(table, splits, 3, 2.0, FAST)
    for sp, row in zip(splits, out.rows):
        labels, scores = out.test_scores[(sp.repetition, sp.direction)]
        up = scores >= row["threshold"]
        seq = table.sequence[sp.test]
        runs = {}
        for s, u, y in zip(seq, up, labels):  # plain loop over test rows in table order
            runs.setdefault(s, []).append((bool(u), int(y)))
        failure = {s: v for s, v in runs.items() if any(y for _, y in v)}
        detected = [s for s, v in failure.items() if any(u for u, _ in v)]
        leads = [len(failure[s]) - 1 - [u for u, _ in failure[s]].index(True) for s in detected]
        onsets = sum(u and (i == 0 or not v[i - 1][0]) for s, v in runs.items() if s not in failure
                     for i, (u, _) in enumerate(v))
        normals = int((labels == 0).sum())
        assert row["events"] == len(failure)
        assert row["event_recall"] == pytest.approx(len(detected) / len(failure))
        assert (math.isnan(row["mean_lead_frames"]) and not leads) or row["mean_lead_frames"] == np.mean(leads)
        assert row["false_alarms"] == onsets
        assert row["false_alarms_per_1k"] == pytest.approx(1000 * onsets / normals)


def test_loso_event_columns_are_empty_without_sequences(tmp_path):
    table = synthetic_feature_table(positives={"log": 8, "protrusion": 8}, normals=40, variants=1, dim=8,
                                    signal="shared")
    summary = run_protocol(table, tmp_path, _config())
    rows = read_results(tmp_path / "results.csv")
    assert all(math.isnan(r[c]) for r in rows for c in EVENT_COLUMNS)
    with (tmp_path / "results.csv").open() as handle:
        raw = list(csv.DictReader(handle))
    assert raw[0]["events"] == "nan"
    assert summary["metrics"]["event_recall"] == {"mean": None, "sd": None}
    assert any("no 'sequence' key" in n for n in summary["notes"])
    assert summary["metrics"]["f2"]["mean"] is not None


def test_results_without_event_columns_read_as_nan_but_are_not_resumed(tmp_path):
    table = _sequenced(seed=1)
    run_protocol(table, tmp_path, _config())
    file = tmp_path / "results.csv"
    lines = file.read_text().splitlines()
    cut = len(RESULT_COLUMNS) - len(EVENT_COLUMNS)
    file.write_text("\n".join(",".join(line.split(",")[:cut]) for line in lines) + "\n")  # an older file
    old = read_results(file)
    assert len(old) == 4 and all(math.isnan(r["event_recall"]) for r in old)
    with pytest.raises(ProtocolError, match=r"missing column\(s\) events, event_recall.*cannot be resumed"):
        run_protocol(table, tmp_path, _config())


def test_event_columns_reach_the_report(tmp_path):
    from gaft.evaluation.report.build import build_report

    for method, strength in (("gaft_qkv_mlp", 12.0), ("frozen_rollout", 0.0)):
        table = _sequenced(strength=strength, seed=2)
        table.meta = {"method": method}
        run_protocol(table, tmp_path / "runs" / method, _config())
    result = build_report([tmp_path / "runs"], tmp_path / "report", draws=50)
    events = {r["method"]: r for r in result["events"]}
    assert events["gaft_qkv_mlp"]["event_recall_mean"] == 1.0
    assert events["gaft_qkv_mlp"]["false_alarms_per_1k_mean"] == 0.0
    assert events["frozen_rollout"]["events_per_direction"] == pytest.approx(3.5)  # 4 log runs, 3 protrusion
    markdown = (tmp_path / "report" / "events.md").read_text()
    assert "| GAFT QKV+MLP | 1.000 ± 0.000 |" in markdown
    with (tmp_path / "report" / "events.csv").open() as handle:
        assert next(csv.reader(handle))[:4] == ["kind", "method", "name", "event_recall_mean"]
    assert "## Event level" in (tmp_path / "report" / "report.md").read_text()
