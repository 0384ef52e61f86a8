import json

import cv2
import numpy as np
import pytest
from rgbd_fixtures import write_set

from gaft.camera import Camera
from gaft.cli import main
from gaft.data.rgbd import DatasetError, FrameError, TraversalSet, load_camera, read_depth

SMALL = Camera(fx=50.0, fy=50.0, cx=15.5, cy=11.5, width=32, height=24)  # small frames keep these tests instant


def small_set(tmp_path, n=2, **kw):
    rng = np.random.default_rng(0)
    frames = []
    for _ in range(n):
        rgb = rng.integers(0, 256, size=(24, 32, 3), dtype=np.uint8)
        depth = rng.uniform(0.5, 4.0, size=(24, 32)).astype(np.float32)
        frames.append((rgb, depth))
    return write_set(tmp_path, frames, SMALL, **kw), frames


def test_reads_png_depth_rgb_order_and_ids(tmp_path):
    root, frames = small_set(tmp_path, depth_scale=0.001)
    ts = TraversalSet(root)
    assert len(ts) == 2 and ts.frame_ids == ["frame_0000", "frame_0001"]
    frame = ts.frame(1)
    rgb, depth = frames[1]
    assert frame.rgb.dtype == np.uint8 and np.array_equal(frame.rgb, rgb)  # RGB, not OpenCV's BGR
    assert frame.depth.dtype == np.float32
    np.testing.assert_allclose(frame.depth, np.round(depth / 0.001) * 0.001, atol=1e-6)
    assert frame.frame_id == "frame_0001" and frame.camera == SMALL


def test_invalid_depth_becomes_zero_npy_and_depth_max(tmp_path):
    depth = np.full((24, 32), 2.0, np.float32)
    depth[0, :4] = [np.nan, np.inf, -np.inf, -1.0]
    depth[1, 0] = 7.0  # beyond depth_max
    root = write_set(tmp_path, [depth], SMALL, depth_format="npy", depth_max=6.0)
    out = TraversalSet(root).frame(0).depth
    assert np.isfinite(out).all()
    assert (out[0, :4] == 0).all() and out[1, 0] == 0 and out[5, 5] == 2.0
    assert (out > 0).sum() == 24 * 32 - 5


def test_camera_accepts_row_major_K(tmp_path):
    path = tmp_path / "camera.json"
    path.write_text(json.dumps({"K": [[500, 0, 320], [0, 510, 240], [0, 0, 1]], "width": 640, "height": 480,
                                "depth_scale": 0.0002}))
    cam = load_camera(path)
    assert cam.camera == Camera(500.0, 510.0, 320.0, 240.0, 640, 480)
    assert cam.depth.scale == 0.0002 and cam.depth.max is None


@pytest.mark.parametrize("change, key", [({"fy": None}, "'fy'"), ({"fx": 0.0}, "fx"), ({"fx": -3}, "fx"),
                                         ({"depth_scale": None}, "'depth_scale'"), ({"width": 0}, "'width'")])
def test_camera_errors_name_the_key(tmp_path, change, key):
    root, _ = small_set(tmp_path, n=1)
    data = json.loads((root / "camera.json").read_text())
    for k, v in change.items():
        if v is None:
            del data[k]
        else:
            data[k] = v
    (root / "camera.json").write_text(json.dumps(data))
    with pytest.raises(DatasetError) as info:
        TraversalSet(root)
    message = str(info.value)
    assert key in message and "camera.json" in message and "line 2" in message


def test_truncated_png_names_file_and_line(tmp_path):
    root, _ = small_set(tmp_path)
    path = root / "depth" / "frame_0001.png"
    path.write_bytes(path.read_bytes()[:60])
    ts = TraversalSet(root)
    ts.frame(0)  # the other frame still reads
    with pytest.raises(FrameError) as info:
        ts.frame(1)
    assert info.value.reason == "unreadable_file"
    assert "frame_0001.png" in str(info.value) and "line 3" in str(info.value)


def test_missing_depth_file(tmp_path):
    root, _ = small_set(tmp_path)
    (root / "depth" / "frame_0000.png").unlink()
    with pytest.raises(FrameError, match=r"depth file .*frame_0000.png does not exist.*line 2") as info:
        TraversalSet(root).frame(0)
    assert info.value.reason == "missing_file"
    with pytest.raises(DatasetError, match=r"line 2: depth file .*frame_0000.png does not exist"):
        TraversalSet(root, check_files=True)


def test_size_mismatch_names_both_files(tmp_path):
    root, _ = small_set(tmp_path)
    cv2.imwrite(str(root / "rgb" / "frame_0001.png"), np.zeros((20, 32, 3), np.uint8))
    with pytest.raises(FrameError) as info:
        TraversalSet(root).frame(1)
    message = str(info.value)
    assert info.value.reason == "size_mismatch"
    assert "rgb/frame_0001.png is 32x20" in message and "depth/frame_0001.png is 32x24" in message


def test_eight_bit_depth_png_is_refused(tmp_path):
    root, _ = small_set(tmp_path)
    cv2.imwrite(str(root / "depth" / "frame_0000.png"), np.full((24, 32), 100, np.uint8))
    with pytest.raises(FrameError, match="looks like a visualisation, not depth: expected 16-bit"):
        TraversalSet(root).frame(0)


def test_read_depth_scale(tmp_path):
    cv2.imwrite(str(tmp_path / "d.png"), np.array([[0, 5000, 65535]], np.uint16))
    cam = load_camera(write_set(tmp_path / "s", [np.ones((1, 3), np.float32)], SMALL, depth_scale=1 / 5000)
                      / "camera.json")
    np.testing.assert_allclose(read_depth(tmp_path / "d.png", cam.depth), [[0.0, 1.0, 13.107]], rtol=1e-6)


@pytest.mark.parametrize("text, match", [
    ("rgb,dpth\na.png,a.png\n", r"line 1: missing column\(s\) depth; unknown column\(s\) dpth; the header"),
    ("rgb,depth\na.png,a.png,extra\n", r"line 2: expected 2 fields, got 3"),
    ("rgb,depth\na.png,a.png\nb.png,\n", r"line 3: empty 'depth'"),
    ("rgb,depth\nx/a.png,a.png\ny/a.png,b.png\n", r"line 3: frame id 'a' .* also on line 2"),
    ("rgb,depth\na.png,a.tif\n", r"line 2: depth 'a.tif' must be one of"),
])
def test_manifest_problems_name_file_and_line(tmp_path, text, match):
    small_set(tmp_path, n=1)
    (tmp_path / "manifest.csv").write_text(text)
    with pytest.raises(DatasetError, match=match):
        TraversalSet(tmp_path)


def test_sequence_and_camera_columns(tmp_path):
    root, _ = small_set(tmp_path, sequences=["s1", "s2"])
    other = json.loads((root / "camera.json").read_text())
    other["fx"] = 99.0
    (root / "cam_b.json").write_text(json.dumps(other))
    lines = (root / "manifest.csv").read_text().splitlines()
    lines[0] += ",camera"
    lines[1] += ","
    lines[2] += ",cam_b.json"
    (root / "manifest.csv").write_text("\n".join(lines) + "\n")
    ts = TraversalSet(root)
    assert ts.sequences == ["s1", "s2"]
    assert ts.frame(0).camera.fx == 50.0 and ts.frame(1).camera.fx == 99.0


def test_data_index_pairs_and_reports_unpaired(tmp_path, capsys):
    for sub in ("rgb/seqA", "rgb/seqB", "depth/seqA", "depth/seqB"):
        (tmp_path / sub).mkdir(parents=True)
    img, dep = np.zeros((24, 32, 3), np.uint8), np.ones((24, 32), np.uint16)
    for name in ("seqA/f1", "seqA/f2", "seqB/f3", "seqB/lonely_rgb"):
        cv2.imwrite(str(tmp_path / "rgb" / f"{name}.png"), img)
    for name in ("seqA/f1", "seqA/f2", "seqB/f3"):
        cv2.imwrite(str(tmp_path / "depth" / f"{name}.png"), dep)
    np.save(tmp_path / "depth" / "seqA" / "lonely_depth.npy", np.ones((24, 32), np.float32))
    assert main(["data", "index", str(tmp_path), "--sequence_from_dir", "true"]) == 0
    captured = capsys.readouterr()
    assert "3 frames in 2 sequence(s)" in captured.out
    assert "RGB files without depth: 1" in captured.err and "rgb/seqB/lonely_rgb.png" in captured.err
    assert "depth files without RGB: 1" in captured.err and "depth/seqA/lonely_depth.npy" in captured.err
    assert (tmp_path / "manifest.csv").read_text().splitlines() == [
        "rgb,depth,sequence",
        "rgb/seqA/f1.png,depth/seqA/f1.png,seqA",
        "rgb/seqA/f2.png,depth/seqA/f2.png,seqA",
        "rgb/seqB/f3.png,depth/seqB/f3.png,seqB",
    ]
    assert main(["data", "index", str(tmp_path)]) == 1  # refuses to replace without --overwrite
    assert "exists" in capsys.readouterr().err
