"""A raw ``Image`` message whose data is shorter than step x height is one corrupt message: counted, not fatal."""

from __future__ import annotations

import csv

import pytest

pytest.importorskip("rosbags")

from bag_fixtures import TOPICS, record  # noqa: E402

from gaft.cli import main  # noqa: E402


def test_a_short_raw_image_message_is_counted_and_the_import_completes(tmp_path, capsys):
    record(tmp_path / "run.bag", False, "rgb8", frames=5, corrupt=(3,))  # message 3: a third of its bytes
    code = main(["data", "import-bag", str(tmp_path / "run.bag"), "--out", str(tmp_path / "set"), *TOPICS,
                 "--progress", "false"])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert "run: 5 frames (4 written, 0 already there, 1 failed)" in out
    assert "frames that could not be decoded: 1" in err and "message 3" in err and "data has" in err
    with open(tmp_path / "set" / "manifest.csv", newline="") as handle:
        assert len(list(csv.DictReader(handle))) == 4
