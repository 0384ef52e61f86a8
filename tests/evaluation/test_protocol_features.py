import numpy as np
import pytest

from gaft.evaluation.features import FeatureFileError, load_features, save_features, synthetic_feature_table


def _arrays(table):
    return {
        "features": table.features, "label": table.label, "scenario": table.scenario, "source": table.source,
        "is_augmented": table.is_augmented, "frame_id": table.frame_id,
    }


@pytest.fixture
def table():
    return synthetic_feature_table({"log": 6, "protrusion": 5}, normals=20, variants=2, dim=4, seed=0)


def test_round_trip_is_exact_and_atomic(tmp_path, table):
    table.meta.update({"method": "gaft_qkv", "run": 3, "pooling": "rollout"})
    path = save_features(tmp_path / "f.npz", table)
    assert path.name == "f.npz" and sorted(p.name for p in tmp_path.iterdir()) == ["f.npz"]  # no temp left
    back = load_features(path)
    for key, value in _arrays(table).items():
        assert np.array_equal(getattr(back, key), value), key
    assert back.meta == table.meta and back.fingerprint() == table.fingerprint()
    assert back.counts() == {"positives": {"log": 6, "protrusion": 5}, "normals": 20, "variants": 22}


def _write(tmp_path, **arrays):
    np.savez(tmp_path / "bad.npz", **arrays)
    return tmp_path / "bad.npz"


def test_missing_key_is_named(tmp_path, table):
    arrays = _arrays(table)
    del arrays["source"]
    with pytest.raises(FeatureFileError, match=r"bad.npz: missing key\(s\) source"):
        load_features(_write(tmp_path, **arrays))


@pytest.mark.parametrize(
    "change,message",
    [
        (lambda a: a.update(label=a["label"].astype(np.int64) * 2), "key 'label' must be 0 or 1"),
        (lambda a: a.update(scenario=np.where(a["label"] == 1, "", a["scenario"])), "positives need a scenario"),
        (lambda a: a.update(frame_id=np.where(a["frame_id"] == "normal/00003", "normal/00002", a["frame_id"])),
         "must be unique"),
        (lambda a: a.update(source=np.where(a["is_augmented"], "ghost", a["source"])), "unknown in"),
        (lambda a: a.update(features=a["features"][:-1]), "must have shape"),
        (lambda a: a.update(scenario=np.where(a["label"] == 1, "log", "")), "at least two scenarios"),
        (lambda a: a.update(features=np.where(np.arange(len(a["label"]))[:, None] == 4, np.nan, a["features"])),
         "NaN or inf in row\\(s\\) 4"),
    ],
)
def test_schema_errors_name_key_and_rows(tmp_path, table, change, message):
    arrays = _arrays(table)
    change(arrays)
    with pytest.raises(FeatureFileError, match=message):
        load_features(_write(tmp_path, **arrays))


def test_object_arrays_and_non_npz_are_refused(tmp_path, table):
    arrays = _arrays(table)
    arrays["frame_id"] = arrays["frame_id"].astype(object)
    with pytest.raises(FeatureFileError, match="key 'frame_id' cannot be read without pickle"):
        load_features(_write(tmp_path, **arrays))
    (tmp_path / "x.npz").write_text("not a zip")
    with pytest.raises(FeatureFileError, match="not a readable .npz"):
        load_features(tmp_path / "x.npz")
    with pytest.raises(FeatureFileError, match="not found"):
        load_features(tmp_path / "missing.npz")


def test_synthetic_table_puts_each_variant_in_its_sources_sequence():
    from gaft.evaluation.features import synthetic_feature_table

    table = synthetic_feature_table({"log": 7, "protrusion": 5}, normals=20, variants=3, dim=4, normal_sequences=2)
    by_id = dict(zip(table.frame_id.tolist(), table.sequence.tolist()))
    assert all(by_id[s] == q for s, q in zip(table.source.tolist(), table.sequence.tolist()))
    assert by_id["log/0000"] == by_id["log/0002"] == "log-run000" != by_id["log/0003"]
