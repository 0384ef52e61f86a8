"""``gaft detect`` on broken input: one located line and an exit status a supervisor can trust.

Each subprocess case runs ``gaft detect`` in its own process (``gaft.cli.main``, the command and the frame
loop as a user runs them); only ``HazardDetector.load`` is replaced by a stand-in detector (probability =
mean red / 255) that can refuse every frame or answer NaN, so the cases do not depend on a bundle. The
in-process cases check the per-frame refusals (truncated JPEG, pixel limit) and the output folder.
"""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
import types
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from gaft.deploy.detect import DetectConfig, detect

REPO = Path(__file__).resolve().parents[2]
DRIVER = """
import sys, types
import numpy as np
mode = sys.argv[1]

class StandIn:
    threshold, input_size = 0.5, 32
    def __call__(self, frames):
        if mode == "refuse":
            raise ValueError("OpenCV(4.10) resize: !ssize.empty()")
        prob = np.array([f[..., 0].mean() / 255.0 for f in frames])
        if mode == "nan":
            prob[:] = np.nan
        heat = np.zeros((len(frames), 4, 4), np.float32)
        return types.SimpleNamespace(probability=prob, alarm=prob >= 0.5, heatmap=heat)

import gaft.deploy.detector
gaft.deploy.detector.HazardDetector.load = staticmethod(lambda path, device="cpu": StandIn())
from gaft.cli import main
sys.exit(main(["detect", "--no_progress", *sys.argv[2:]]))
"""


def gaft_detect(mode: str, *argv: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": ""}
    return subprocess.run([sys.executable, "-c", DRIVER, mode, *argv], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=300)


def _frames(folder: Path, n: int = 4) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in range(n):
        path = folder / f"f{i}.png"
        cv2.imwrite(str(path), np.full((24, 32, 3), 40 * i, np.uint8))
        paths.append(path)
    return paths


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("detect_inputs")
    junk = root / "junk"
    junk.mkdir()
    for name in ("a.png", "b.jpg", "c.png"):
        (junk / name).write_bytes(b"not an image at all")
    gone = root / "gone"
    gone.mkdir()
    (gone / "manifest.csv").write_text("path,label,scenario\nimages/x0.png,0,log\nimages/x1.png,1,log\n")
    _frames(root / "good")
    climb = root / "set"
    climb.mkdir()
    (climb / "manifest.csv").write_text("path,label,scenario\n../good/f0.png,0,log\n/etc/hostname,1,log\n")
    return root


CASES = {
    # mode, input, exit status, the line's start, what the line must name
    "a folder of non-images": ("ok", "junk", 1, "gaft detect: the run failed: no frame could be scored: all 3",
                               "a.png"),
    "a bundle that refuses every frame": ("refuse", "good", 1, "gaft detect: the run failed: no frame",
                                          "the detector refused the frame"),
    "manifest rows outside its folder": ("ok", "set", 2, "gaft detect: --input:",
                                         "manifest.csv:2: path '../good/f0.png' leaves the manifest's folder"),
}


def _check(status: int, stderr: str, out: Path, start: str, named: str) -> None:
    assert "Traceback" not in stderr, stderr
    lines = [line for line in stderr.splitlines() if line.startswith(start)]
    assert len(lines) == 1 and named in lines[0], stderr
    if status == 1:  # the run ended: its summary says why it failed
        summary = json.loads((out / "summary.json").read_text())
        assert summary["failure"] and summary["failure"] in lines[0]
        assert summary["frames"]["processed"] == 0


@pytest.mark.parametrize("case", list(CASES))
def test_gaft_detect_broken_input_is_one_located_line_and_a_non_zero_exit(case, inputs, tmp_path):
    mode, name, status, start, named = CASES[case]
    out = tmp_path / "out"
    result = gaft_detect(mode, "--detector", str(tmp_path), "--input", str(inputs / name), "--out", str(out),
                         cwd=tmp_path)
    assert result.returncode == status, result.stderr
    _check(status, result.stderr, out, start, named)


class NaNs:
    threshold, input_size = 0.5, 32

    def __call__(self, frames):
        nan = np.full(len(frames), np.nan)
        return types.SimpleNamespace(probability=nan, alarm=nan >= 0.5, logit=nan,
                                     heatmap=np.zeros((len(frames), 4, 4), np.float32))


@pytest.mark.parametrize("case", ["a manifest whose files are all missing", "a detector that answers NaN"])
def test_more_failed_runs_through_the_command(case, inputs, tmp_path, monkeypatch, capsys):
    """The same contract in this process (the command's code path, without another interpreter's start)."""
    import gaft.deploy.detector
    from gaft.cli import main

    detector = NaNs() if "NaN" in case else StandIn()
    monkeypatch.setattr(gaft.deploy.detector.HazardDetector, "load", staticmethod(lambda path, device: detector))
    name, named = ("good", "non-finite probability (nan)") if "NaN" in case else ("gone", "manifest.csv:2: file not")
    out = tmp_path / "out"
    code = main(["detect", "--detector", str(tmp_path), "--input", str(inputs / name), "--out", str(out),
                 "--no_progress"])
    assert code == 1
    _check(1, capsys.readouterr().err, out, "gaft detect: the run failed: no frame could be scored", named)


def _png_header_only(path: Path, width: int, height: int) -> None:
    """A PNG whose header claims ``width`` x ``height`` (a decode bomb's header; the file is tiny)."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64))
                     + chunk(b"IEND", b""))


class StandIn:
    """Probability = mean red / 255; ``crash_on_call`` raises an unexpected error (a killed run) on that call."""

    threshold, input_size = 0.5, 32

    def __init__(self, crash_on_call: int = -1) -> None:
        self.calls, self.crash_on_call = 0, crash_on_call

    def __call__(self, frames):
        self.calls += 1
        if self.calls == self.crash_on_call:
            raise RuntimeError("killed")
        prob = np.array([f[..., 0].mean() / 255.0 for f in frames])
        return types.SimpleNamespace(probability=prob, alarm=prob >= 0.5,
                                     heatmap=np.zeros((len(frames), 4, 4), np.float32))


QUIET = {"progress": False}


def test_a_truncated_jpeg_and_a_decode_bomb_are_unreadable_frames(tmp_path):
    folder = tmp_path / "frames"
    _frames(folder, 4)
    jpeg = cv2.imencode(".jpg", np.random.default_rng(0).integers(0, 255, (120, 160, 3), dtype=np.uint8))[1]
    (folder / "f5.jpg").write_bytes(jpeg.tobytes()[: int(jpeg.size * 0.4)])  # cut at 40 %
    assert cv2.imread(str(folder / "f5.jpg")) is not None  # OpenCV alone decodes it ("Premature end", stderr)
    _png_header_only(folder / "f6.png", 15000, 15000)
    messages: list[str] = []
    summary = detect(StandIn(), folder, tmp_path / "out", DetectConfig(**QUIET), log=messages.append)
    assert summary["frames"]["processed"] == 4 and summary["frames"]["unreadable"] == 2
    errors = {u["name"]: u["error"] for u in summary["unreadable"]}
    assert "JPEG end marker (FFD9): truncated" in errors["f5.jpg"]
    assert "15000x15000 = 225 megapixels, over the limit of 67 megapixels" in errors["f6.png"]
    assert summary["failure"] is None  # two of six frames failed: the run is useful
    assert len(messages) == 2 and "f6.png" in messages[1]


def test_outside_root_is_allowed_explicitly(inputs, tmp_path):
    summary = detect(StandIn(), inputs / "set", tmp_path / "out", DetectConfig(allow_outside_root=True, **QUIET),
                     log=lambda _: None)
    assert summary["frames"]["seen"] == 2  # both rows read (the second may be no image on this machine)


def test_an_earlier_run_is_cleared_and_a_crashed_run_leaves_no_summary(tmp_path):
    folder = tmp_path / "frames"
    _frames(folder, 6)
    out = tmp_path / "out"
    detect(StandIn(), folder, out, DetectConfig(overlay="png", batch_size=2, **QUIET))
    assert len(list((out / "overlays").glob("*.png"))) == 6 and (out / "summary.json").is_file()
    (out / "notes.txt").write_text("the user's own file")
    with pytest.raises(RuntimeError, match="killed"):
        detect(StandIn(crash_on_call=2), folder, out, DetectConfig(overlay="png", batch_size=2, **QUIET))
    assert not (out / "summary.json").exists()  # no summary of another run beside this run's partial outputs
    assert sorted(p.name for p in (out / "overlays").glob("*.png")) == ["000000.png", "000001.png"]
    assert (out / "notes.txt").read_text() == "the user's own file"  # only detect's own outputs are removed
    summary = detect(StandIn(), folder, out, DetectConfig(max_frames=3, **QUIET))
    assert not (out / "overlays").exists() and summary["frames"]["seen"] == 3
    assert json.loads((out / "summary.json").read_text())["frames"]["seen"] == 3


def test_most_frames_failing_is_a_failed_run(tmp_path):
    from gaft.deploy.detect import run_failure

    assert run_failure({"seen": 10, "processed": 4, "unreadable": 6}, [{"name": "a", "error": "gone"}]) == \
        "most frames failed: 6 of 10 (first: a: gone)"
    assert run_failure({"seen": 10, "processed": 5, "unreadable": 5}, []) is None
    assert run_failure({"seen": 0, "processed": 0, "unreadable": 0}, []) is None  # nothing arrived: not a failure


def test_a_non_finite_threshold_is_refused_before_the_first_frame(tmp_path):
    from gaft.deploy.detect import DetectError

    folder = tmp_path / "frames"
    _frames(folder, 2)
    detector = StandIn()
    detector.threshold = float("nan")
    with pytest.raises(DetectError, match="threshold is nan; expected a finite number"):
        detect(detector, folder, tmp_path / "out", DetectConfig(**QUIET))
    assert detector.calls == 0
