"""Follow-ups of the deployment side: detect's manifests through the one manifest reader, bundles fixed to their
working grid, and the adapter sidecar check of ``gaft probe fit`` and ``gaft export``."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from manifest_fixtures import LATIN1

from gaft.deploy.sources import Manifest, SourceError, open_source

pytestmark = pytest.mark.usefixtures("one_thread")


def _images(root: Path, n: int = 3) -> list[str]:
    (root / "images").mkdir(parents=True, exist_ok=True)
    names = []
    for i in range(n):
        cv2.imwrite(str(root / "images" / f"f{i}.png"), np.full((20, 24, 3), 50 * i, np.uint8))
        names.append(f"images/f{i}.png")
    return names


# detect's manifest source reads through gaft.data.manifest ------------------------------------------


def test_detect_manifest_reads_hazard_and_traversal_forms_with_their_columns(tmp_path):
    names = _images(tmp_path)
    (tmp_path / "manifest.csv").write_bytes(
        ("\ufeffpath,label,scenario,sequence,frame_id,timestamp,extra\n"
         f"{names[0]},0,,s1,a,10.5,x\n\n{names[1]},1,cliff,s1,,11,y\n").encode())
    source = open_source(tmp_path)
    assert isinstance(source, Manifest) and source.total == 2 and source.has_labels and source.has_timestamps
    frames = list(source)
    assert [(f.name, f.label, f.scenario, f.sequence, f.timestamp) for f in frames] == [
        ("a", 0, "", "s1", 10.5), (names[1], 1, "cliff", "s1", 11.0)]  # frame_id falls back on the path
    assert frames[1].rgb.shape == (20, 24, 3) and int(frames[1].rgb[0, 0, 0]) == 50
    traversal = tmp_path / "trav.csv"
    traversal.write_text(f"rgb,depth,timestamp\n{names[2]},d.png,\n")
    (frame,) = list(open_source(traversal))
    assert (frame.name, frame.label, frame.timestamp) == (names[2], None, None)


def test_detect_manifest_problems_are_located_lines(tmp_path):
    names = _images(tmp_path)
    file = tmp_path / "m.csv"
    file.write_bytes(b"path,label,timestamp\n" + f"{names[0]},0,1\n".encode() + LATIN1 + b",1,2\n"
                     + f"{names[1]},2,nan\n{names[2]},1\n".encode())
    with pytest.raises(SourceError) as info:
        open_source(file)
    text = str(info.value)
    assert text.startswith(f"4 problem(s) in {file}:")
    assert f"{file}:3: not UTF-8 text (byte 0xe9" in text  # the Latin-1 line, with its first bad byte
    assert f"{file}:4: timestamp 'nan' is not a finite number of seconds" in text
    assert f"{file}:4: label must be 0 or 1, got '2'" in text
    assert f"{file}:5: expected 3 fields, got 2" in text
    file.write_text("path,path\na.png,b.png\n")  # a single problem stays one line
    with pytest.raises(SourceError, match=rf"^{file}:1: repeated column\(s\) path;"):
        open_source(file)
    with pytest.raises(SourceError, match=rf"^{tmp_path / 'gone.csv'}: manifest not found$"):
        Manifest(tmp_path / "gone.csv")
    (tmp_path / "empty.csv").write_text("")
    with pytest.raises(SourceError, match=r"empty\.csv:1: empty file"):
        open_source(tmp_path / "empty.csv")
    (tmp_path / "header.csv").write_text("path,label\n")
    with pytest.raises(SourceError, match=r"header\.csv: no rows"):
        open_source(tmp_path / "header.csv")


def test_detect_manifest_keeps_paths_below_its_folder_unless_allowed(tmp_path):
    names = _images(tmp_path / "store")
    inner = tmp_path / "set"
    inner.mkdir()
    (inner / "manifest.csv").write_text(f"path\n../store/{names[0]}\n../store/{names[1]}\n")
    with pytest.raises(SourceError, match=r"manifest\.csv:2: path '\.\./store/images/f0\.png' leaves the "
                                          r"manifest's folder.*\(and 1 more row\).*--allow_outside_root true"):
        open_source(inner)
    frames = list(open_source(inner, allow_outside_root=True))
    assert [f.error for f in frames] == [None, None] and frames[1].rgb is not None
