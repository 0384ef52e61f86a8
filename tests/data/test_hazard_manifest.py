import cv2
import numpy as np
import pytest

from gaft.data.hazard import HazardManifest, ManifestError


def _image(path, bgr=(0, 0, 255)):
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.full((6, 8, 3), bgr, dtype=np.uint8))


def _manifest(root, text):
    root.mkdir(parents=True, exist_ok=True)
    (root / "manifest.csv").write_text(text)
    return root


def test_valid_manifest_loads_and_reads_rgb(tmp_path):
    for name in ("a.png", "b.png", "c.png", "d.png"):
        _image(tmp_path / "img" / name)
    root = _manifest(
        tmp_path,
        "path,label,scenario,sequence\nimg/a.png,1,log,r1\nimg/b.png,1,protrusion,r2\nimg/c.png,0,,t1\nimg/d.png,0,,t1\n",
    )
    m = HazardManifest.load(root, decode=True)
    assert len(m) == 4 and m.scenarios == ["log", "protrusion"]
    assert m[0].frame_id == "img/a.png" and m[0].sequence == "r1" and m[2].scenario == ""
    assert m.labels.tolist() == [1, 1, 0, 0]
    rgb = m.read_rgb(0)
    assert rgb.shape == (6, 8, 3) and rgb[0, 0].tolist() == [255, 0, 0]  # stored BGR red → RGB red


def test_every_problem_is_listed_with_its_line(tmp_path):
    for name in ("a.png", "b.png", "c.png", "e.png"):
        _image(tmp_path / name)
    (tmp_path / "broken.png").write_bytes(b"not an image at all")
    root = _manifest(
        tmp_path,
        "path,label,scenario,frame_id\n"
        "a.png,1,log,f1\n"  # 2: fine
        "b.png,2,log,f2\n"  # 3: bad label
        "c.png,1,,f3\n"  # 4: positive without scenario
        "e.png,0,log,f4\n"  # 5: normal with a scenario
        "a.png,0,,f5\n"  # 6: duplicate path
        "c.png,0,,f1\n"  # 7: duplicate path and duplicate frame id
        "missing.png,0,,f7\n"  # 8: missing file
        "broken.png,0,,f8\n"  # 9: unreadable
        "x.png,0\n",  # 10: wrong field count
    )
    with pytest.raises(ManifestError) as info:
        HazardManifest.load(root)
    messages = [str(p) for p in info.value.problems]
    name = str(root / "manifest.csv")
    expected = [
        f"{name}:3: label must be 0 or 1, got '2'",
        f"{name}:4: positive (label 1) without a scenario",
        f"{name}:5: normal (label 0) has scenario 'log'",
        f"{name}:6: duplicate path 'a.png' (first on line 2)",
        f"{name}:7: duplicate frame_id 'f1' (first on line 2)",
        f"{name}:8: file 'missing.png' not found",
        f"{name}:9: file 'broken.png' is not a readable image",
        f"{name}:10: expected 4 fields, got 2",
        f"{name}: LOSO needs positives of at least two scenarios, found ['log']",
    ]
    for text in expected:
        assert any(m.startswith(text) for m in messages), (text, messages)
    assert "problems in the hazard manifest" in str(info.value)


def test_missing_columns_and_missing_manifest(tmp_path):
    with pytest.raises(ManifestError, match="manifest not found"):
        HazardManifest.load(tmp_path)
    _manifest(tmp_path, "path,label\na.png,1\n")
    with pytest.raises(ManifestError, match=r"manifest.csv:1: missing column\(s\) scenario"):
        HazardManifest.load(tmp_path)
