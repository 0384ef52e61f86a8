"""``gaft detect --clips K``: per alarm onset an MP4 of the K frames before and after, a JSON line and an index."""

from __future__ import annotations

import json
import types
from pathlib import Path

import cv2
import numpy as np
import pytest

from gaft.deploy.detect import DetectConfig, detect


class ByRed:
    """Probability = the frame's red value / 255 (the frames below plant it)."""

    threshold, input_size = 0.5, 32

    def __call__(self, frames):
        prob = np.array([f[0, 0, 0] / 255.0 for f in frames])
        heat = np.stack([np.linspace(0, 1, 16, dtype=np.float32).reshape(4, 4)] * len(frames))
        return types.SimpleNamespace(probability=prob, alarm=prob >= 0.5, heatmap=heat)


def _folder(folder: Path, probabilities: list[float]) -> None:
    folder.mkdir()
    for i, p in enumerate(probabilities):
        frame = np.zeros((60, 80, 3), np.uint8)
        frame[..., 2] = int(round(p * 255))  # red, as BGR
        frame[..., 1] = 60
        cv2.imwrite(str(folder / f"f{i:02d}.png"), frame)


def _frame_count(path: Path) -> int:
    capture, count = cv2.VideoCapture(str(path)), 0
    assert capture.isOpened()
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        assert frame.shape[1] == 80 and frame.shape[0] > 60  # the overlay above the probability trace
        count += 1
    return count


def test_every_onset_gets_a_clip_readable_by_opencv(tmp_path):
    # onsets at frames 1 (one frame before it), 6 and 13 (the input ends one frame after it); K = 3
    prob = [0.1, 0.9, 0.9, 0.1, 0.1, 0.2, 0.8, 0.1, 0.1, 0.1, 0.1, 0.1, 0.3, 0.7, 0.2]
    _folder(tmp_path / "frames", prob)
    out = tmp_path / "out"
    summary = detect(ByRed(), tmp_path / "frames", out, DetectConfig(clips=3, batch_size=4, progress=False))
    records = [json.loads(line) for line in (out / "clips" / "clips.jsonl").read_text().splitlines()]
    assert [r["onset_frame"] for r in records] == [1, 6, 13]
    assert [r["frames"] for r in records] == [[0, 1, 2, 3, 4], [3, 4, 5, 6, 7, 8, 9], [10, 11, 12, 13, 14]]
    assert records[1]["probabilities"] == pytest.approx([prob[i] for i in range(3, 10)], abs=2e-3)
    assert records[1]["alarm"] == [False, False, False, True, False, False, False]
    assert records[0]["names"][1] == "f01.png" and records[0]["time"] is None
    for r in records:
        assert _frame_count(out / "clips" / r["clip"]) == len(r["frames"])
    index = (out / "clips" / "index.md").read_text()
    assert all(f"[{r['clip']}]({r['clip']})" in index for r in records) and "3 alarm onset(s)" in index
    assert summary["clips"] == {"count": 3, "frames_before_after": 3}
    assert summary["files"]["clips"] == str(out / "clips" / "index.md")
    assert not list((out / "clips").glob(".*"))  # no temporary file left


def test_gaft_detect_clips_option(tmp_path, monkeypatch, capsys):
    import gaft.deploy.detector
    from gaft.cli import main

    _folder(tmp_path / "frames", [0.1, 0.9, 0.1, 0.1])
    monkeypatch.setattr(gaft.deploy.detector.HazardDetector, "load", staticmethod(lambda path, device: ByRed()))
    out = tmp_path / "out"
    assert main(["detect", "--detector", str(tmp_path), "--input", str(tmp_path / "frames"), "--out", str(out),
                 "--clips", "2", "--no_progress"]) == 0
    assert f"clips: {out / 'clips' / 'index.md'}" in capsys.readouterr().out
    (record,) = [json.loads(line) for line in (out / "clips" / "clips.jsonl").read_text().splitlines()]
    assert record["frames"] == [0, 1, 2, 3] and _frame_count(out / "clips" / record["clip"]) == 4
    assert main(["detect", "--detector", str(tmp_path), "--input", str(tmp_path / "frames"), "--out", str(out),
                 "--clips", "-1"]) == 2
    assert "clips must be at least 0, got -1" in capsys.readouterr().err
