"""One manifest reader (gaft.data.manifest) behind the hazard and traversal readers: per-line refusals."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from manifest_fixtures import LATIN1, png_header_only
from rgbd_fixtures import write_set

from gaft.camera import Camera
from gaft.data.hazard import HazardManifest, ManifestError
from gaft.data.manifest import ManifestFileError, read_manifest
from gaft.data.rgbd import DatasetError, FrameError, TraversalSet

SMALL = Camera(fx=50.0, fy=50.0, cx=15.5, cy=11.5, width=32, height=24)


def test_the_reader_names_each_line_that_is_not_utf8_and_reads_the_rest(tmp_path):
    path = tmp_path / "manifest.csv"
    path.write_bytes(b"\xef\xbb\xbfpath,label\na.png,1\n" + LATIN1 + b",0\n\"c\nd.png\",1\ne.png\n")
    manifest = read_manifest(path, ("path", "label"), form="path,label")
    assert [(m.line, m.values["path"]) for m in manifest.lines] == [(2, "a.png"), (4, "c\nd.png")]
    assert manifest.problems[0][0] == 3 and "not UTF-8" in manifest.problems[0][1] and "0xe9" in manifest.problems[0][1]
    assert manifest.problems[1] == (6, "expected 2 fields, got 1 (header: path,label)")
    with pytest.raises(ManifestFileError, match=r"empty\.csv:1: empty file"):
        (tmp_path / "empty.csv").write_text("")
        read_manifest(tmp_path / "empty.csv", ("path",), form="path")


def test_a_non_utf8_hazard_manifest_is_a_located_problem(tmp_path):
    for name in ("a.png", "b.png", "c.png"):
        cv2.imwrite(str(tmp_path / name), np.zeros((16, 16, 3), np.uint8))
    (tmp_path / "manifest.csv").write_bytes(b"path,label,scenario\na.png,1,log\nb.png,1,rock\nc.png,0,\n"
                                            + LATIN1 + b",0,\n")
    with pytest.raises(ManifestError) as info:
        HazardManifest.load(tmp_path)
    assert [str(p).split(": ", 1)[0] for p in info.value.problems] == [f"{tmp_path / 'manifest.csv'}:5"]
    assert "not UTF-8" in str(info.value)


def test_a_non_utf8_traversal_manifest_is_a_located_problem(tmp_path):
    root = write_set(tmp_path / "s", [np.ones((24, 32), np.float32)], SMALL)
    (root / "manifest.csv").write_bytes((root / "manifest.csv").read_bytes() + LATIN1 + b"," + LATIN1 + b"\n")
    with pytest.raises(DatasetError, match=r"manifest\.csv, line 3: not UTF-8 text \(byte 0xe9"):
        TraversalSet(root)


def test_an_image_whose_header_claims_a_huge_size_is_refused_per_line(tmp_path):
    bomb = png_header_only(100_000, 100_000)
    for name in ("a.png", "b.png", "c.png"):
        cv2.imwrite(str(tmp_path / name), np.zeros((16, 16, 3), np.uint8))
    (tmp_path / "bomb.png").write_bytes(bomb)
    (tmp_path / "manifest.csv").write_text("path,label,scenario\na.png,1,log\nb.png,1,rock\nc.png,0,\nbomb.png,0,\n")
    with pytest.raises(ManifestError, match=r"manifest\.csv:5: file 'bomb.png' is not a readable image: .*100000"):
        HazardManifest.load(tmp_path)
    # the traversal reader: the frame is a counted failure naming its file and line, never a decode
    root = write_set(tmp_path / "s", [np.ones((24, 32), np.float32)], SMALL)
    rgb = next(p for p in root.rglob("*.png") if "rgb" in str(p.relative_to(root)))
    rgb.write_bytes(bomb)
    with pytest.raises(FrameError, match=r"100000.*manifest\.csv, line 2") as info:
        TraversalSet(root).frame(0)
    assert info.value.reason == "unreadable_file"


def test_timestamps_that_are_not_numbers_are_refused_and_odd_ones_warned_about(tmp_path):
    from gaft.data.check import timestamp_warnings

    root = write_set(tmp_path / "s", [np.ones((24, 32), np.float32)] * 4, SMALL)
    rows = (root / "manifest.csv").read_text().splitlines()
    stamped = [rows[0] + ",timestamp"] + [f"{row},{t}" for row, t in zip(rows[1:], ["10", "yesterday", "nan", ""],
                                                                             strict=True)]
    (root / "manifest.csv").write_text("\n".join(stamped) + "\n")
    with pytest.raises(DatasetError) as info:
        TraversalSet(root)
    assert "line 3: timestamp 'yesterday' is not a number of seconds" in str(info.value)
    assert "line 4: timestamp 'nan' is not a finite number" in str(info.value) and "line 5" not in str(info.value)
    stamped = [rows[0] + ",timestamp"] + [f"{row},{t}" for row, t in zip(rows[1:], ["10", "12", "11", "5e9"],
                                                                             strict=True)]
    (root / "manifest.csv").write_text("\n".join(stamped) + "\n")
    warnings = timestamp_warnings(TraversalSet(root), now=1e9)
    assert len(warnings) == 2, warnings
    assert "1 timestamp(s) lie in the future" in warnings[0] and "line 5" in warnings[0]
    assert "backwards 1 time(s)" in warnings[1] and "line 4: 11.000 s after 12.000 s (line 3)" in warnings[1]
    assert timestamp_warnings(TraversalSet(root), now=6e9) == [warnings[1]]
