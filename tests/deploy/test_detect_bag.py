"""``gaft detect`` straight from robot logs: ROS 1 and ROS 2 bags written with rosbags' own writers.

The frames the detector sees must be the images written into the bag, in order, with their header stamps
as timestamps; a short raw message or a cut JPEG is an unreadable frame, not the end; ``--events`` gives the
event metrics against verified interventions (the ``gaft data hazard-set`` file and rule).
"""

from __future__ import annotations

import csv
import hashlib
import json
import types
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags")

from bag_fixtures import NS, T0, record  # noqa: E402

from gaft.deploy.detect import DetectConfig, detect  # noqa: E402
from gaft.deploy.sources import open_source  # noqa: E402

TOPIC = "/camera/color/image_raw"
QUIET = {"progress": False}


def key(rgb: np.ndarray) -> str:
    return hashlib.sha1(np.ascontiguousarray(rgb).tobytes()).hexdigest()


class Planted:
    """Probability looked up by the frame's pixels (0.1 for frames not planted); records what it saw."""

    threshold, input_size = 0.5, 32

    def __init__(self, planted: dict[str, float] | None = None) -> None:
        self.planted, self.seen = planted or {}, []

    def __call__(self, frames):
        self.seen += [np.array(f) for f in frames]
        prob = np.array([self.planted.get(key(f), 0.1) for f in frames])
        return types.SimpleNamespace(probability=prob, alarm=prob >= 0.5,
                                     heatmap=np.zeros((len(frames), 4, 4), np.float32))


def rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as handle:
        return list(csv.DictReader(handle))


@pytest.mark.parametrize("ros2, colour", [(True, "rgb8"), (False, "jpeg")])
def test_detect_on_a_bag_sees_the_images_written_with_their_stamps(tmp_path, ros2, colour):
    bag = tmp_path / ("run" if ros2 else "run.bag")
    rec = record(bag, ros2, colour, frames=6, corrupt=(2,))  # message 2 cut to a third of its data
    detector = Planted()
    messages: list[str] = []
    summary = detect(detector, bag, tmp_path / "out", DetectConfig(topic=TOPIC, batch_size=4, **QUIET),
                     log=messages.append)
    got = rows(tmp_path / "out" / "detections.csv")
    kept = [i for i in range(6) if i != 2]
    assert [g["name"] for g in got] == [f"run_{i:06d}" for i in kept]
    assert [float(g["timestamp"]) for g in got] == pytest.approx([rec.rgb_stamps[i] / NS for i in kept], abs=1e-6)
    for seen, i in zip(detector.seen, kept):  # the pixels written (a JPEG as OpenCV decodes it)
        assert np.array_equal(seen, rec.rgb[i])
    assert summary["input"]["kind"] == "bag" and summary["frames"]["unreadable"] == 1
    (bad,) = summary["unreadable"]
    assert bad["name"] == "run_000002" and f"topic {TOPIC}, message 2" in bad["error"]
    assert ("data has" in bad["error"]) if colour == "rgb8" else ("truncated" in bad["error"])
    assert summary["failure"] is None and len(messages) == 1


def test_a_bag_needs_its_topic_and_the_topic_must_exist(tmp_path):
    from gaft.data.bags import BagError
    from gaft.deploy.sources import SourceError

    record(tmp_path / "run.bag", False, frames=2)
    with pytest.raises(SourceError, match="a ROS bag; name its image topic with --topic"):
        open_source(tmp_path / "run.bag")
    with pytest.raises(BagError, match=r"no topic '/nope' \(given by --topic\); its topics are: .*image_raw"):
        open_source(tmp_path / "run.bag", topic="/nope")
    with pytest.raises(BagError, match="carries sensor_msgs/msg/CameraInfo"):
        open_source(tmp_path / "run.bag", topic="/camera/color/camera_info")


def test_events_give_the_event_metrics_of_a_bag(tmp_path, monkeypatch, capsys):
    """20 frames 0.1 s apart; an intervention at 1.0 s: positives in [0.7, 0.95] s, normals 0.5 s away."""
    import gaft.deploy.detector
    from gaft.cli import main

    rec = record(tmp_path / "run", True, frames=20, jitter_ms=0.0)
    t = (np.array(rec.rgb_stamps) - T0) / NS
    event = T0 + NS  # 1.0 s after the first frame
    positives = np.flatnonzero((t >= 0.7) & (t <= 0.95))
    normals = np.flatnonzero(np.abs(t - 1.0) >= 0.5)
    assert positives.tolist() == [7, 8, 9] and normals.tolist() == [0, 1, 2, 3, 4, 5, 15, 16, 17, 18, 19]
    planted = {key(rec.rgb[8]): 0.9, key(rec.rgb[3]): 0.8, key(rec.rgb[12]): 0.95}  # 12: between, not evaluated
    events = tmp_path / "events.csv"
    events.write_text(f"bag,time,scenario,note\nrun,{event // NS}.{event % NS:09d},log,checked\n"
                      "other,1700000000.5,protrusion,another bag\n")
    monkeypatch.setattr(gaft.deploy.detector.HazardDetector, "load", staticmethod(lambda p, device: Planted(planted)))
    out = tmp_path / "out"
    assert main(["detect", "--detector", str(tmp_path), "--input", str(tmp_path / "run"), "--topic", TOPIC,
                 "--events", str(events), "--window", "0.3", "--margin", "0.05", "--gap", "0.5", "--out", str(out),
                 "--no_progress"]) == 0
    result = json.loads((out / "events.json").read_text())
    assert (result["events"], result["detected"]) == (1, 1)
    (outcome,) = result["outcomes"]
    assert outcome["sequence"] == "run_log_01" and outcome["lead_frames"] == 1  # alarm at 8, last positive 9
    assert outcome["lead_seconds"] == pytest.approx(0.1, abs=1e-6)
    assert result["false_alarms"] == 1 and result["normal_frames"] == 11  # the alarm at frame 3
    assert result["frames_evaluated"] == 14 and result["frames_detected"] == 20
    assert result["interventions"][0]["frames"] == 3
    printed = capsys.readouterr().out
    assert "events: 1/1 failure sequences alarmed" in printed and "bag " in printed
    assert len(rows(out / "detections.csv")) == 20
