
import cv2
import numpy as np
import pytest
from hazard_fixtures import make_hazard_set

from gaft.data.augment import augment
from gaft.data.hazard import ManifestError
from gaft.data.hazard_datamodule import HazardDataModule
from gaft.data.preprocess import normalize_rgb, preprocess


def test_rows_variants_only_for_positives_20_by_default(tmp_path):
    root = make_hazard_set(tmp_path / "hz", positives={"log": 3, "protrusion": 2}, normals=4)
    dm = HazardDataModule(str(root))
    dm.setup("test")
    rows = dm.rows
    assert len(rows) == 9 + 5 * 20
    assert not rows.is_augmented[:9].any() and rows.is_augmented[9:].all()
    assert (rows.label[rows.is_augmented] == 1).all()  # normals never get variants
    assert (rows.source[:9] == rows.frame_id[:9]).all()
    assert rows.frame_id[9] == "img/000.png#aug00" and rows.frame_id[9 + 19] == "img/000.png#aug19"
    assert rows.source[9 + 20] == "img/001.png" and rows.variant[9 + 21] == 1
    assert (rows.scenario[9 + 60 :] == "protrusion").all() and (rows.scenario[9 : 9 + 60] == "log").all()
    assert rows.sequence is not None and rows.sequence[9] == "log-run0"
    assert len(np.unique(rows.frame_id)) == len(rows)


def test_setup_runs_once_and_items_follow_the_documented_pipeline(tmp_path):
    root = make_hazard_set(tmp_path / "hz", positives={"log": 2, "protrusion": 2}, normals=3)
    dm = HazardDataModule(str(root), variants=3, augment_seed=7, size=28, crop=40)
    dm.setup("test")
    first = dm.dataset
    dm.setup("predict")
    assert dm.dataset is first
    full = cv2.cvtColor(cv2.imread(str(root / "img/001.png")), cv2.COLOR_BGR2RGB)
    row = 7 + 3 * 1 + 2  # variant 2 of the second positive
    assert dm.rows.frame_id[row] == "img/001.png#aug02"
    expected = normalize_rgb(preprocess(rgb=augment(full, "img/001.png", 2, seed=7), size=28, crop=40).rgb)
    item = first[row]
    assert item["image"].shape == (3, 28, 28) and int(item["index"]) == row
    np.testing.assert_array_equal(item["image"].numpy(), expected)
    # deterministic: a second data module serves the same pixels; another seed does not
    again = HazardDataModule(str(root), variants=3, augment_seed=7, size=28, crop=40)
    again.setup("test")
    np.testing.assert_array_equal(again.dataset[row]["image"].numpy(), expected)
    other = HazardDataModule(str(root), variants=3, augment_seed=8, size=28, crop=40)
    other.setup("test")
    assert not np.array_equal(other.dataset[row]["image"].numpy(), expected)
    # originals are not augmented
    original = normalize_rgb(preprocess(rgb=full, size=28, crop=40).rgb)
    np.testing.assert_array_equal(first[1]["image"].numpy(), original)


def test_loader_covers_every_row_in_order(tmp_path):
    root = make_hazard_set(tmp_path / "hz", positives={"log": 2, "protrusion": 2}, normals=3)
    dm = HazardDataModule(str(root), variants=2, batch_size=4)
    dm.setup("test")
    batches = list(dm.test_dataloader())
    assert all(set(b) == {"index", "image"} for b in batches)
    assert np.concatenate([b["index"].numpy() for b in batches]).tolist() == list(range(7 + 4 * 2))


def test_cache_settings_change_with_data_and_augmentation(tmp_path):
    root = make_hazard_set(tmp_path / "hz", positives={"log": 2, "protrusion": 2}, normals=3)
    a = HazardDataModule(str(root), variants=2)
    a.setup()
    b = HazardDataModule(str(root), variants=3)
    b.setup()
    assert a.cache_settings()["manifest"] == b.cache_settings()["manifest"]
    assert a.cache_settings() != b.cache_settings()
    before = a.cache_settings()["manifest"]
    cv2.imwrite(str(root / "img/000.png"), np.zeros((48, 64, 3), np.uint8))
    c = HazardDataModule(str(root), variants=2)
    c.setup()
    assert c.cache_settings()["manifest"] != before


def test_setup_reports_every_manifest_problem_before_compute(tmp_path):
    root = make_hazard_set(tmp_path / "hz", positives={"log": 2, "protrusion": 2}, normals=2)
    text = (root / "manifest.csv").read_text().splitlines()
    text[2] = text[2].replace(",1,log,", ",3,log,")  # line 3: bad label
    text.append("img/nothere.png,0,,t9")  # line 8: missing file
    (root / "manifest.csv").write_text("\n".join(text) + "\n")
    dm = HazardDataModule(str(root))
    with pytest.raises(ManifestError) as err:
        dm.setup("test")
    message = str(err.value)
    assert "manifest.csv:3: label must be 0 or 1" in message and "manifest.csv:8: file 'img/nothere.png'" in message
    assert dm.dataset is None


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="variants >= 0"):
        HazardDataModule("x", variants=-1)
