import csv
import json

import numpy as np
import pytest

from gaft.evaluation.features import FeatureTable, synthetic_feature_table
from gaft.evaluation.protocol import ProtocolConfig, ProtocolError, run_protocol
from gaft.evaluation.splits import LosoSplitter, grouped_stratified_folds
from gaft.heads import ProbeConfig
from gaft.reproducibility import Comparison, compare_csv, compare_json

FAST = ProbeConfig(steps=80, lr=5e-2)
SMALL = {"positives": {"log": 12, "protrusion": 10}, "normals": 150, "variants": 4, "dim": 16}


pytestmark = pytest.mark.usefixtures("one_thread")


def _table(signal="none", seed=0, **kw):
    return synthetic_feature_table(**{**SMALL, **kw}, signal=signal, seed=seed)


def _run(table, out, **kw):
    meta = {k: kw.pop(k) for k in ("method", "run", "adapter_params") if k in kw}
    kw = {"repetitions": 2, "chunk": 2, "probe": FAST, "progress": False, "tensorboard": False, **kw}
    return run_protocol(table, out, ProtocolConfig(**kw), meta)


def _rows(out):
    with open(out / "results.csv", newline="") as handle:
        return list(csv.DictReader(handle))


def _permuted(table, seed=5):
    perm = np.random.default_rng(seed).permutation(len(table))
    return FeatureTable(
        features=table.features[perm], label=table.label[perm], scenario=table.scenario[perm],
        source=table.source[perm], is_augmented=table.is_augmented[perm], frame_id=table.frame_id[perm],
        sequence=None if table.sequence is None else table.sequence[perm], meta=table.meta,
    )


def test_no_split_leaks_and_counts_add_up(tmp_path):
    table = _table()
    splitter = LosoSplitter(table, seed=3)
    for rep in range(4):
        seen_positives = {}
        for sp in splitter.splits(rep):
            test_ids, train_ids = set(table.frame_id[sp.test]), set(table.frame_id[sp.train])
            assert not table.is_augmented[sp.test].any()
            assert not test_ids & train_ids
            assert not test_ids & set(table.source[sp.train])  # no variant of a test frame trains
            heldout = (table.label == 1) & ~table.is_augmented & (table.scenario == sp.heldout)
            in_test = np.isin(np.flatnonzero(heldout), sp.test)
            assert in_test.all() and len(sp.test) == len(set(sp.test.tolist()))
            assert not (table.scenario[sp.train] == sp.heldout).any()
            seen_positives[sp.heldout] = int(heldout.sum())
            # inner folds: a source frame and its variants share a fold; every fold holds both classes
            pairs = np.unique(np.char.add(table.source[sp.train], sp.fold.astype(str)))
            assert len(pairs) == len(np.unique(table.source[sp.train]))
            for f in range(5):
                assert set(table.label[sp.train][sp.fold == f]) == {0, 1}
        # the normal parts of one repetition partition the normals
        normals = np.concatenate([sp.test[table.label[sp.test] == 0] for sp in splitter.splits(rep)])
        assert sorted(normals.tolist()) == sorted(np.flatnonzero(table.label == 0).tolist())

    out = tmp_path / "run"
    _run(table, out, repetitions=2, seed=3)
    counts = table.counts()["positives"]
    sizes = {(sp.repetition, sp.direction): len(sp.test) for r in range(2) for sp in splitter.splits(r)}
    for row in _rows(out):
        tp, fp, fn, tn = (int(row[k]) for k in ("tp", "fp", "fn", "tn"))
        assert tp + fn == counts[row["heldout_scenario"]]
        assert tp + fp + fn + tn == sizes[(int(row["repetition"]), int(row["direction"]))]
        assert int(row["zero_recall"]) == int(tp == 0)


def test_splits_ignore_row_order_and_method():
    table = _table()
    other_method = _table(signal="shared", seed=9)  # same frames, other features
    shuffled = _permuted(table)
    a, b, c = (LosoSplitter(t, seed=1) for t in (table, shuffled, other_method))
    for rep in range(3):
        for sa, sb, sc in zip(a.splits(rep), b.splits(rep), c.splits(rep)):
            assert sa.split_id == sb.split_id == sc.split_id
            assert set(table.frame_id[sa.test]) == set(shuffled.frame_id[sb.test])
            assert set(table.frame_id[sa.train]) == set(shuffled.frame_id[sb.train])
            fold_a = dict(zip(table.frame_id[sa.train], sa.fold))
            fold_b = dict(zip(shuffled.frame_id[sb.train], sb.fold))
            assert fold_a == fold_b
    assert a.split(0, 0).split_id != a.split(1, 0).split_id  # repetitions draw new partitions
    assert a.split(0, 0).split_id != LosoSplitter(table, seed=2).split(0, 0).split_id


def test_sequence_split_keeps_sequences_whole():
    table = _table(normal_sequences=12)
    splitter = LosoSplitter(table, seed=0, normal_split_by="sequence")
    for sp in splitter.splits(0):
        test_seq = set(table.sequence[sp.test][table.label[sp.test] == 0])
        train_seq = set(table.sequence[sp.train][table.label[sp.train] == 0])
        assert test_seq and not test_seq & train_seq


def test_grouped_stratified_folds_balance_classes():
    labels = np.array([1] * 21 * 7 + [0] * 103)
    groups = np.array([f"p{i // 21}" for i in range(21 * 7)] + [f"n{i}" for i in range(103)])
    fold = grouped_stratified_folds(labels, groups, 5, np.random.default_rng(0))
    pos_groups = np.bincount(fold[labels == 1], minlength=5) // 21
    assert sorted(pos_groups.tolist()) == [1, 1, 1, 2, 2]
    assert np.ptp(np.bincount(fold[labels == 0], minlength=5)) <= 1


@pytest.mark.numerics
def test_interrupted_run_writes_the_same_results(tmp_path):
    table = _table(seed=4)
    _run(table, tmp_path / "straight", repetitions=4, chunk=3)
    _run(table, tmp_path / "resumed", repetitions=2, chunk=3)
    assert len(_rows(tmp_path / "resumed")) == 4
    summary = _run(table, tmp_path / "resumed", repetitions=4, chunk=3)
    assert summary["repetitions_done"] == 4
    # The resumed run batched its repetitions as 0-1 then 2-3, the straight run as 0-2 then 3: another chunking
    # sums the batched probes' floats in another order, so the contract promises the counts exactly (this
    # table's scores lie away from the thresholds) and the floats within its tolerance, not the bytes.
    found = Comparison()
    assert not compare_csv(tmp_path / "resumed" / "results.csv", tmp_path / "straight" / "results.csv", found)
    straight = json.loads((tmp_path / "straight" / "summary.json").read_text())
    assert not compare_json(summary["metrics"], straight["metrics"], "metrics", found)
    with pytest.raises(ProtocolError, match=r"folds: recorded 5, requested 4"):
        _run(table, tmp_path / "resumed", repetitions=4, chunk=3, folds=4)
    with pytest.raises(ProtocolError, match="features"):
        _run(_table(seed=5), tmp_path / "resumed", repetitions=4, chunk=3)


@pytest.mark.numerics
def test_batched_protocol_matches_the_sequential_oracle(tmp_path):
    table = _table(signal="shared", seed=2, dim=8, variants=2, normals=90, strength=1.0)
    cfg = ProbeConfig(steps=40, lr=5e-2)
    _run(table, tmp_path / "batched", probe=cfg, repetitions=1, chunk=1)
    _run(table, tmp_path / "oracle", probe=cfg, repetitions=1, chunk=1, backend="sequential")
    batched, oracle = _rows(tmp_path / "batched"), _rows(tmp_path / "oracle")
    assert len(batched) == len(oracle) == 2
    for a, b in zip(batched, oracle):
        assert a["split_id"] == b["split_id"]
        assert float(a["threshold"]) == pytest.approx(float(b["threshold"]), abs=1e-4)
        for key in ("tp", "fp", "fn", "tn"):
            assert a[key] == b[key]
        for key in ("f2", "inner_cv_f2", "outer_train_f2"):
            assert abs(float(a[key]) - float(b[key])) <= 1e-6


def test_random_features_do_not_beat_always_hazard(tmp_path):
    summary = _run(_table("none", seed=6, normals=240), tmp_path, repetitions=4, chunk=4)
    f2 = summary["metrics"]["f2"]["mean"]
    assert f2 <= summary["references"]["always_hazard_f2"] + 0.05
    assert f2 < 0.5


def test_shared_signal_transfers_and_scenario_signal_does_not(tmp_path):
    shared = _run(_table("shared", seed=7, strength=8.0, dim=8), tmp_path / "shared")
    assert shared["metrics"]["f2"]["mean"] > 0.95
    specific = _run(_table("scenario", seed=7, strength=8.0, dim=8), tmp_path / "specific")
    assert specific["metrics"]["inner_cv_f2"]["mean"] > 0.9
    assert specific["metrics"]["outer_train_f2"]["mean"] > 0.9
    assert specific["metrics"]["f2"]["mean"] < 0.5


def test_summary_shape(tmp_path):
    table = _table()
    table.meta.update({"method": "frozen_rollout", "pooling": "rollout", "notes": ["from the extractor"]})
    s = _run(table, tmp_path, repetitions=3, chunk=2, run=None, adapter_params=0)
    assert set(s) == {
        "method", "run", "adapter_params", "pooling", "protocol", "repetitions_done", "counts", "metrics",
        "zero_recall_rate", "references", "notes",
    }
    assert s["method"] == "frozen_rollout" and s["run"] is None and s["pooling"] == "rollout"
    assert s["protocol"] == {
        "seed": 0, "repetitions": 3, "folds": 5, "beta": 2.0, "normal_split_by": "frame",
        "scenarios": ["log", "protrusion"],
    }
    assert s["counts"] == {"positives": {"log": 12, "protrusion": 10}, "normals": 150, "variants": 88}
    names = {"f2", "recall", "precision", "inner_cv_f2", "outer_train_f2", "predicted_positive_rate",
             "event_recall", "mean_lead_frames", "false_alarms_per_1k"}
    assert set(s["metrics"]) == names
    rows = _rows(tmp_path)
    rep_f2 = [np.mean([float(r["f2"]) for r in rows if r["repetition"] == str(k)]) for k in range(3)]
    assert s["metrics"]["f2"]["mean"] == pytest.approx(np.mean(rep_f2))
    assert s["metrics"]["f2"]["sd"] == pytest.approx(np.std(rep_f2, ddof=1))
    pi = np.mean([(int(r["tp"]) + int(r["fn"])) / sum(int(r[k]) for k in ("tp", "fp", "fn", "tn")) for r in rows])
    assert s["references"]["prevalence"] == pytest.approx(pi)
    assert s["references"]["always_hazard_f2"] == pytest.approx(5 * pi / (4 * pi + 1))
    assert "from the extractor" in s["notes"]
    assert json.loads((tmp_path / "summary.json").read_text()) == s


@pytest.mark.parametrize(("change", "key"), [({"beta": float("nan")}, "protocol.beta"),
                                             ({"probe": {"lr": float("nan")}}, "probe.lr"),
                                             ({"probe": {"gamma": float("inf")}}, "probe.gamma")])
def test_non_finite_settings_are_refused_naming_the_key(change, key):
    with pytest.raises(ValueError, match=key):
        ProtocolConfig.coerce(change)
