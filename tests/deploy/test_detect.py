"""``gaft detect``: the four inputs, unreadable frames, the temporal alarm, overlays, event evaluation, the command.

The detector is a stand-in with the interface of :class:`gaft.deploy.detector.HazardDetector`
(``threshold``, ``input_size``, ``__call__`` → probability, alarm, heatmap).
"""

from __future__ import annotations

import csv
import hashlib
import json
import shutil
import sys
import types
from pathlib import Path

import cv2
import numpy as np
import pytest
from synth_fixtures import tiny_dataset

from gaft.deploy.detect import CSV_COLUMNS, DetectConfig, DetectError, detect
from gaft.deploy.sources import Camera, ImageFolder, Manifest, SourceError, VideoFile, natural_key, open_source
from gaft.evaluation.events import temporal_alarm


class Result(types.SimpleNamespace):
    pass


class StandIn:
    """Probability = mean red value / 255, or a planted value looked up by the frame's pixels."""

    def __init__(self, threshold: float = 0.5, planted: dict[str, float] | None = None, refuse_width: int = -1,
                 interrupt_on_call: int = -1) -> None:
        self.threshold = threshold
        self.input_size = 32
        self.planted = planted
        self.refuse_width = refuse_width
        self.interrupt_on_call = interrupt_on_call
        self.calls = 0
        self.batch_sizes: list[int] = []

    def __call__(self, rgb):
        frames = [rgb] if isinstance(rgb, np.ndarray) and rgb.ndim == 3 else list(rgb)
        self.calls += 1
        if self.calls == self.interrupt_on_call:
            raise KeyboardInterrupt
        if any(f.shape[1] == self.refuse_width for f in frames):
            raise ValueError("frame too small")
        self.batch_sizes.append(len(frames))
        if self.planted is not None:
            prob = np.array([self.planted[pixel_key(f)] for f in frames])
        else:
            prob = np.array([f[..., 0].mean() / 255.0 for f in frames])
        heat = np.stack([np.linspace(0, 1, 16, dtype=np.float32).reshape(4, 4)] * len(frames))
        return Result(probability=prob.astype(np.float32), alarm=prob >= self.threshold, heatmap=heat)


def pixel_key(rgb: np.ndarray) -> str:
    return hashlib.sha1(np.ascontiguousarray(rgb).tobytes()).hexdigest()


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as handle:
        return list(csv.DictReader(handle))


QUIET = {"progress": False}


@pytest.fixture(scope="module")
def hazard(tmp_path_factory) -> Path:
    return tiny_dataset(tmp_path_factory) / "hazard"


def _manifest_rows(root: Path) -> list[dict[str, str]]:
    return read_csv(root / "manifest.csv")


def _frames(n: int, shape=(48, 64)) -> list[np.ndarray]:
    """Frames whose red channel steps through 0..255: probability known from the index."""
    out = []
    for i in range(n):
        frame = np.zeros((*shape, 3), dtype=np.uint8)
        frame[..., 0] = int(round(255 * ((i * 37) % n) / max(n - 1, 1)))
        frame[..., 1] = 90
        out.append(frame)
    return out


def _write_folder(folder: Path, frames: list[np.ndarray], stem: str = "f") -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, frame in enumerate(frames):
        path = folder / f"{stem}{i + 1}.png"  # f1 .. fN: natural order differs from text order
        cv2.imwrite(str(path), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
        paths.append(path)
    return paths


# inputs ------------------------------------------------------------------------------------------


def test_open_source_picks_the_reader_from_the_input(tmp_path, hazard):
    folder = tmp_path / "imgs"
    _write_folder(folder, _frames(3))
    assert isinstance(open_source(folder), ImageFolder)
    assert isinstance(open_source(hazard), Manifest) and isinstance(open_source(hazard / "manifest.csv"), Manifest)
    with pytest.raises(SourceError, match="no such file or folder"):
        open_source(tmp_path / "missing")
    with pytest.raises(SourceError, match="camera 57: OpenCV cannot open it"):
        open_source("57")
    (tmp_path / "empty").mkdir()
    with pytest.raises(SourceError, match="no image files"):
        open_source(tmp_path / "empty")
    bad = tmp_path / "bad.csv"
    bad.write_text("image,label\na.png,1\n")
    with pytest.raises(SourceError, match=r"bad\.csv:1: .*'path'.*'rgb'"):
        open_source(bad)
    assert sorted(["f10.png", "f2.png", "f1.png"], key=natural_key) == ["f1.png", "f2.png", "f10.png"]


def test_detect_on_the_synthetic_hazard_set_with_event_evaluation(tmp_path, hazard):
    rows = _manifest_rows(hazard)
    by_seq: dict[str, list[int]] = {}
    for i, r in enumerate(rows):
        by_seq.setdefault(r["sequence"], []).append(i)
    failures = sorted({r["sequence"] for r in rows if r["label"] == "1"})
    normals = sorted({r["sequence"] for r in rows if r["label"] == "0"})
    # plant: every failure sequence but the first alarms on its last frame; one normal sequence has a
    # three-frame alarm stretch and another a single frame: two false alarms (onsets), four frames in alarm
    prob = np.full(len(rows), 0.1)
    for s in failures[1:]:
        prob[by_seq[s][-1]] = 0.9
    prob[by_seq[normals[0]][5:8]] = 0.8
    prob[by_seq[normals[1]][0]] = 0.7
    planted = {}
    for i, r in enumerate(rows):
        rgb = cv2.cvtColor(cv2.imread(str(hazard / r["path"])), cv2.COLOR_BGR2RGB)
        planted[pixel_key(rgb)] = float(prob[i])
    detector = StandIn(planted=planted)
    out = tmp_path / "out"
    summary = detect(detector, hazard, out, DetectConfig(evaluate=True, batch_size=16, **QUIET))

    got = read_csv(out / "detections.csv")
    assert tuple(got[0]) == CSV_COLUMNS
    assert [g["name"] for g in got] == [r["frame_id"] for r in rows]
    assert [g["sequence"] for g in got] == [r["sequence"] for r in rows]
    assert np.allclose([float(g["probability"]) for g in got], prob, atol=1e-6)
    assert [int(g["alarm"]) for g in got] == (prob >= 0.5).astype(int).tolist()
    assert summary["frames"] == {"seen": len(rows), "processed": len(rows), "unreadable": 0,
                                 "above_threshold": len(failures) - 1 + 4, "in_alarm": len(failures) - 1 + 4,
                                 "alarm_onsets": len(failures) - 1 + 2}
    events = json.loads((out / "events.json").read_text())
    assert (events["events"], events["detected"]) == (len(failures), len(failures) - 1)
    assert events["event_recall"] == pytest.approx((len(failures) - 1) / len(failures))
    assert events["mean_lead_frames"] == 0.0  # alarmed on the last pre-intervention frame only
    assert events["false_alarms"] == 2 and events["alarm_frame_rate"] == pytest.approx(4 / events["normal_frames"])
    assert events["normal_frames"] == sum(len(by_seq[s]) for s in normals)
    assert events["false_alarms_per_1k"] == pytest.approx(2000 / events["normal_frames"])
    assert events["timestamps"] is False and events["false_alarms_per_minute"] is None
    missed = [o for o in events["outcomes"] if not o["detected"]]
    assert [o["sequence"] for o in missed] == [failures[0]]
    assert summary["events"]["event_recall"] == events["event_recall"]


def test_manifest_timestamps_give_leads_and_false_alarms_in_seconds(tmp_path, hazard):
    rows = _manifest_rows(hazard)
    log_run = [i for i, r in enumerate(rows) if r["sequence"] == "log_r00"]
    normal = [i for i, r in enumerate(rows) if r["sequence"] == "normal_t000"]
    keep = log_run + normal
    file = tmp_path / "stamped.csv"  # absolute paths, frames 0.25 s apart, written in reverse time order
    with file.open("w", newline="") as handle:
        w = csv.writer(handle)
        w.writerow(["path", "label", "scenario", "sequence", "frame_id", "timestamp"])
        for j, i in reversed(list(enumerate(keep))):
            r = rows[i]
            w.writerow([str(hazard / r["path"]), r["label"], r["scenario"], r["sequence"], r["frame_id"],
                        f"{1700000000 + 0.25 * j:.9f}"])
    planted = {}
    for j, i in enumerate(keep):
        rgb = cv2.cvtColor(cv2.imread(str(hazard / rows[i]["path"])), cv2.COLOR_BGR2RGB)
        # the log run alarms on its first frame (lead 1 frame, 0.25 s); the normal stretch on two frames
        planted[pixel_key(rgb)] = 0.9 if j == 0 or keep[j] in normal[10:12] else 0.1
    # absolute paths leave the manifest's folder: allowed explicitly
    detect(StandIn(planted=planted), file, tmp_path / "out", DetectConfig(evaluate=True, allow_outside_root=True,
                                                                          **QUIET))
    events = json.loads((tmp_path / "out" / "events.json").read_text())
    (outcome,) = events["outcomes"]
    assert (outcome["lead_frames"], outcome["lead_seconds"]) == (1, pytest.approx(0.25))
    assert events["false_alarms"] == 1
    assert events["normal_seconds"] == pytest.approx(0.25 * len(normal))
    assert events["false_alarms_per_minute"] == pytest.approx(60 / (0.25 * len(normal)))
    got = read_csv(tmp_path / "out" / "detections.csv")
    assert float(got[0]["timestamp"]) == pytest.approx(1700000000 + 0.25 * (len(keep) - 1))


def test_detect_on_a_video_written_with_opencv_from_the_hazard_frames(tmp_path, hazard):
    rows = _manifest_rows(hazard)[:30]
    video = tmp_path / "drive.mp4"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (640, 480))
    assert writer.isOpened()
    for r in rows:
        writer.write(cv2.resize(cv2.imread(str(hazard / r["path"])), (640, 480)))
    writer.release()
    source = open_source(video)
    assert isinstance(source, VideoFile) and source.total == 30 and source.fps == 10.0
    detector = StandIn(threshold=0.3)
    summary = detect(detector, source, tmp_path / "out", DetectConfig(batch_size=7, **QUIET))
    got = read_csv(tmp_path / "out" / "detections.csv")
    assert [int(g["frame"]) for g in got] == list(range(30))
    assert np.allclose([float(g["timestamp"]) for g in got], np.arange(30) / 10.0)
    # the same numbers as the detector on each frame OpenCV decodes from the file
    capture, direct = cv2.VideoCapture(str(video)), []
    for _ in range(30):
        ok, bgr = capture.read()
        direct.append(float(detector(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)).probability[0]))
    assert np.allclose([float(g["probability"]) for g in got], direct, atol=1e-6)
    assert summary["input"]["kind"] == "video" and summary["frames"]["processed"] == 30


def test_an_image_folder_with_a_corrupted_file_is_counted_and_completes(tmp_path, hazard):
    rows = _manifest_rows(hazard)[:12]
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, r in enumerate(rows):
        shutil.copyfile(hazard / r["path"], folder / f"frame{i + 1}.png")
    (folder / "frame5.png").write_bytes(b"\x89PNG\r\n\x1a\n this is not an image")
    (folder / "notes.txt").write_text("not a frame")
    messages: list[str] = []
    summary = detect(StandIn(), folder, tmp_path / "out", DetectConfig(batch_size=4, **QUIET), log=messages.append)
    got = read_csv(tmp_path / "out" / "detections.csv")
    names = [f"frame{i}.png" for i in range(1, 13) if i != 5]
    assert [g["name"] for g in got] == names  # natural order: frame10 after frame9
    assert [int(g["frame"]) for g in got] == [i for i in range(12) if i != 4]
    assert summary["frames"]["seen"] == 12 and summary["frames"]["unreadable"] == 1
    (bad,) = summary["unreadable"]
    assert (bad["frame"], bad["name"]) == (4, "frame5.png") and "cannot decode" in bad["error"]
    assert len(messages) == 1 and "frame5.png" in messages[0]
    assert summary["stopped_by"] == "end of input"
    assert not (tmp_path / "out" / ".detections.csv.partial").exists()


def test_a_frame_the_detector_refuses_is_skipped_alone(tmp_path):
    frames = _frames(6)
    frames[2] = np.zeros((40, 20, 3), dtype=np.uint8)
    folder = tmp_path / "frames"
    _write_folder(folder, frames)
    summary = detect(StandIn(refuse_width=20), folder, tmp_path / "out", DetectConfig(batch_size=6, **QUIET),
                     log=lambda _: None)
    assert summary["frames"]["processed"] == 5 and summary["unreadable"][0]["name"] == "f3.png"
    assert "refused" in summary["unreadable"][0]["error"]


# alarm and batching ------------------------------------------------------------------------------


def test_temporal_alarm_and_batching(tmp_path):
    folder = tmp_path / "frames"
    _write_folder(folder, _frames(23))
    results = []
    for batch in (1, 5, 23):
        detector = StandIn()
        detect(detector, folder, tmp_path / f"b{batch}", DetectConfig(alarm="2/3", batch_size=batch, **QUIET))
        assert max(detector.batch_sizes) == batch
        results.append(read_csv(tmp_path / f"b{batch}" / "detections.csv"))
    assert results[0] == results[1] == results[2]
    above = np.array([int(g["above"]) for g in results[0]], dtype=bool)
    assert above.any() and not above.all()
    assert [int(g["alarm"]) for g in results[0]] == temporal_alarm(above, 2, 3).astype(int).tolist()
    with pytest.raises(ValueError, match=r"'k/n'"):
        DetectConfig(alarm="two of three")
    with pytest.raises(DetectError, match="evaluate needs a hazard manifest.*image folder"):
        detect(StandIn(), folder, tmp_path / "e", DetectConfig(evaluate=True, **QUIET))


def test_max_frames_stops_the_run(tmp_path):
    folder = tmp_path / "frames"
    _write_folder(folder, _frames(20))
    summary = detect(StandIn(), folder, tmp_path / "out", DetectConfig(max_frames=7, batch_size=3, **QUIET))
    assert summary["frames"]["seen"] == 7 and summary["stopped_by"] == "max_frames"
    assert len(read_csv(tmp_path / "out" / "detections.csv")) == 7


def test_ctrl_c_ends_the_run_with_the_frames_done(tmp_path):
    folder = tmp_path / "frames"
    _write_folder(folder, _frames(20))
    summary = detect(StandIn(interrupt_on_call=3), folder, tmp_path / "out", DetectConfig(batch_size=4, **QUIET))
    assert summary["stopped_by"] == "interrupted"
    assert len(read_csv(tmp_path / "out" / "detections.csv")) == 8  # two batches done


# overlays ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("mode", ["png", "mp4"])
def test_overlays(tmp_path, mode):
    folder = tmp_path / "frames"
    _write_folder(folder, _frames(6, shape=(120, 160)))
    detect(StandIn(), folder, tmp_path / "out", DetectConfig(overlay=mode, **QUIET))
    if mode == "png":
        files = sorted((tmp_path / "out" / "overlays").glob("*.png"))
        assert [f.name for f in files] == [f"{i:06d}.png" for i in range(6)]
        image = cv2.imread(str(files[0]))
        assert image.shape == (120, 160, 3)
        original = cv2.imread(str(folder / "f1.png"))
        assert np.abs(image.astype(int) - original.astype(int)).sum() > 0  # something was drawn
    else:
        capture = cv2.VideoCapture(str(tmp_path / "out" / "overlay.mp4"))
        assert int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) == 6
        ok, frame = capture.read()
        assert ok and frame.shape == (120, 160, 3)


# camera ------------------------------------------------------------------------------------------


class FakeCapture:
    """A camera that delivers numbered frames (a dropped one at read 3)."""

    def __init__(self, index):
        self.index, self.reads = index, 0

    def isOpened(self):
        return True

    def get(self, prop):
        return 30.0 if prop == cv2.CAP_PROP_FPS else 0.0

    def read(self):
        self.reads += 1
        if self.reads == 3:
            return False, None
        return True, np.full((48, 64, 3), (self.reads * 20) % 256, dtype=np.uint8)

    def release(self):
        pass


def test_camera_runs_to_max_frames_and_appends_rows(tmp_path, monkeypatch):
    import gaft.deploy.sources as sources

    monkeypatch.setattr(sources.cv2, "VideoCapture", FakeCapture)
    out = tmp_path / "live"
    for _ in range(2):
        source = open_source("0", max_frames=5)
        assert isinstance(source, Camera)
        summary = detect(StandIn(), source, out, DetectConfig(max_frames=5, batch_size=2, **QUIET),
                         log=lambda _: None)
        assert summary["frames"]["seen"] == 5 and summary["frames"]["unreadable"] == 1
    got = read_csv(out / "detections.csv")
    assert len(got) == 8  # two runs of four frames, appended under one header
    assert all(g["timestamp"] for g in got)


# the command -------------------------------------------------------------------------------------


@pytest.fixture
def fake_bundle(monkeypatch, tmp_path):
    """``gaft.deploy.detector.HazardDetector.load`` returning the stand-in (the bundle folder is not read)."""
    module = types.ModuleType("gaft.deploy.detector")
    loaded = []

    class HazardDetector:
        @staticmethod
        def load(path, device="cpu"):
            loaded.append((str(path), device))
            return StandIn()

    module.HazardDetector = HazardDetector
    monkeypatch.setitem(sys.modules, "gaft.deploy.detector", module)
    bundle = tmp_path / "bundle"
    bundle.mkdir()
    return bundle, loaded


def test_gaft_detect_command(tmp_path, fake_bundle, capsys):
    from gaft.cli import main

    bundle, loaded = fake_bundle
    folder = tmp_path / "frames"
    _write_folder(folder, _frames(5))
    out = tmp_path / "out"
    code = main(["detect", "--detector", str(bundle), "--input", str(folder), "--out", str(out), "--alarm", "1/2",
                 "--batch_size", "2", "--no_progress", "--overlay", "png"])
    assert code == 0 and loaded == [(str(bundle), "cpu")]
    printed = capsys.readouterr().out
    assert "5 frames detected, 0 unreadable" in printed and "alarm 1/2" in printed
    summary = json.loads((out / "summary.json").read_text())
    assert summary["alarm"]["rule"] == "1/2" and summary["detector"]["bundle"] == str(bundle)
    assert len(list((out / "overlays").glob("*.png"))) == 5

    assert main(["detect", "--detector", str(bundle), "--input", str(folder), "--out", str(out),
                 "--alarm", "3/2"]) == 2
    assert "--alarm: alarm rule k/n needs 1 <= k <= n, got 3/2" in capsys.readouterr().err
    assert main(["detect", "--detector", str(bundle), "--input", str(folder), "--out", str(out),
                 "--evaluate", "--no_progress"]) == 2
    assert "evaluate needs a hazard manifest" in capsys.readouterr().err
    assert main(["detect", "--detector", str(bundle), "--input", str(tmp_path / "nope"), "--out", str(out)]) == 2
    assert "--input:" in capsys.readouterr().err


# a real detector bundle --------------------------------------------------------------------------


def _tiny_bundle(path: Path, threshold: float) -> Path:
    """A detector bundle of the tiny random ViT with a random probe, written by the bundle writer."""
    import torch

    from gaft.backbone import BackboneConfig
    from gaft.data.preprocess import IMAGENET_MEAN, IMAGENET_STD
    from gaft.deploy.bundle import write_bundle
    from gaft.deploy.network import DetectorNetwork

    with pytest.warns(Warning):  # random initialisation
        backbone = BackboneConfig(name="tiny", img_size=42).build()
    weight = torch.randn(backbone.embed_dim, generator=torch.Generator().manual_seed(0))
    network = DetectorNetwork(backbone, weight, torch.zeros(1)).eval()
    return write_bundle(path, network, name="tiny", adapter=None,
                        probe={"threshold": threshold, "threshold_by": "cv", "estimate": {}},
                        preprocess={"size": 42, "crop": 448, "mean": IMAGENET_MEAN.tolist(),
                                    "std": IMAGENET_STD.tolist()},
                        provenance={"test": True})


def test_gaft_detect_with_a_real_bundle_matches_the_detector(tmp_path, hazard, capsys):
    from gaft.cli import main
    from gaft.deploy.detector import HazardDetector

    rows = _manifest_rows(hazard)
    detector = HazardDetector.load(_tiny_bundle(tmp_path / "bundle", threshold=0.0))
    direct = detector([cv2.cvtColor(cv2.imread(str(hazard / r["path"])), cv2.COLOR_BGR2RGB) for r in rows])
    # a threshold in the middle of the scores, so that both answers occur
    threshold = float(np.median(direct.logit))
    bundle = _tiny_bundle(tmp_path / "bundle", threshold=threshold)
    out = tmp_path / "out"
    assert main(["detect", "--detector", str(bundle), "--input", str(hazard), "--out", str(out), "--evaluate",
                 "--alarm", "2/3", "--batch_size", "16", "--no_progress", "--overlay", "mp4"]) == 0
    got = read_csv(out / "detections.csv")
    assert np.allclose([float(g["probability"]) for g in got], direct.probability, atol=2e-6)
    above = direct.logit >= threshold
    assert [int(g["above"]) for g in got] == above.astype(int).tolist()
    seq = np.array([r["sequence"] for r in rows])
    assert [int(g["alarm"]) for g in got] == temporal_alarm(above, 2, 3, seq).astype(int).tolist()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["detector"]["threshold"] == pytest.approx(threshold)
    assert summary["detector"]["crop"] == 448 and summary["detector"]["input_size"] == 42
    events = json.loads((out / "events.json").read_text())
    assert events["events"] == len({r["sequence"] for r in rows if r["label"] == "1"})
    assert "failure sequences alarmed before the intervention" in capsys.readouterr().out
    assert int(cv2.VideoCapture(str(out / "overlay.mp4")).get(cv2.CAP_PROP_FRAME_COUNT)) == len(rows)
