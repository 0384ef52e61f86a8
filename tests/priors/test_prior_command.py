import json

import cv2
import numpy as np
import pytest
from rgbd_fixtures import Scene, render, write_set

from gaft.camera import Camera
from gaft.cli import main
from gaft.priors.cache import read_prior

QVGA = Camera(fx=262.5, fy=262.5, cx=159.5, cy=119.5, width=320, height=240)  # crop 240, resize to 224


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """Ten frames: four good, four with broken files, one without depth, one without ground in the seed rows."""
    root = tmp_path_factory.mktemp("set")
    frames = []
    for i in range(10):
        r = render(Scene(pitch_deg=20.0 + 2 * i), QVGA, 240, 320)
        frames.append((r.rgb(), r.depth))
    frames[8] = (frames[8][0], np.zeros((240, 320)))
    hidden = frames[9][1].copy()
    hidden[-60:] = 0
    frames[9] = (frames[9][0], hidden)
    write_set(root, frames, QVGA)
    depth = root / "depth"
    (depth / "frame_0004.png").write_bytes((depth / "frame_0004.png").read_bytes()[:200])  # truncated
    (depth / "frame_0005.png").unlink()
    cv2.imwrite(str(depth / "frame_0006.png"), np.full((240, 320), 9, np.uint8))  # an 8-bit visualisation
    cv2.imwrite(str(root / "rgb" / "frame_0007.png"), np.zeros((200, 320, 3), np.uint8))
    return root


def summary(out):
    return json.loads((out / "summary.json").read_text())


def test_bad_frames_are_counted_and_never_stop_the_run(dataset, tmp_path, capsys):
    out = tmp_path / "priors"
    assert main(["prior", "--data", str(dataset), "--out", str(out), "--preview", "2"]) == 0
    s = summary(out)
    assert s["frames"] == 10 and s["done"] == 6 and s["ok"] == 4 and s["invalid_prior"] == 2
    assert s["unreadable"] == 4 and s["skipped"] == 0
    assert s["failures"] == {"bad_depth_format": 1, "missing_file": 1, "no_valid_depth": 1, "size_mismatch": 1,
                             "too_few_seed_points": 1, "unreadable_file": 1}
    messages = {e["frame"]: e["message"] for e in s["errors"]}
    assert "line 6" in messages["frame_0004"] and "frame_0004.png" in messages["frame_0004"]
    assert "expected 16-bit" in messages["frame_0006"]
    assert "rgb/frame_0007.png" in messages["frame_0007"] and "depth/frame_0007.png" in messages["frame_0007"]
    assert "frame_0005" in capsys.readouterr().err
    prior, valid = read_prior(out, "frame_0000", size=224)
    assert prior.dtype == valid.dtype == np.float32 and prior.shape == (224, 224)
    assert 0.9 * 224 * 224 > valid.sum() > 0.5 * 224 * 224 and 0 < prior.max() <= 1
    _, failed = read_prior(out, "frame_0009")
    assert failed.max() == 0  # an invalid prior is stored with W_valid ≡ 0
    assert not (out / "frame_0005.npz").exists()
    assert sorted(p.name for p in (out / "previews").iterdir()) == ["frame_0000.png", "frame_0009.png"]
    assert cv2.imread(str(out / "previews" / "frame_0000.png")).shape[1] > 4 * 224
    assert json.loads((out / "prior.json").read_text())["prior"]["name"] == "proximity"

    # resume: done frames are skipped, broken ones retried
    mtime = (out / "frame_0000.npz").stat().st_mtime_ns
    assert main(["prior", "--data", str(dataset), "--out", str(out)]) == 0
    s = summary(out)
    assert s["done"] == 0 and s["skipped"] == 6 and s["unreadable"] == 4
    assert (out / "frame_0000.npz").stat().st_mtime_ns == mtime

    # other parameters are refused, naming the key, unless --overwrite
    assert main(["prior", "--data", str(dataset), "--out", str(out), "--prior.lam", "0.5"]) == 2
    err = capsys.readouterr().err
    assert "prior.lam" in err and "--overwrite" in err
    assert main(["prior", "--data", str(dataset), "--out", str(out), "--prior.lam", "0.5", "--overwrite", "true"]) == 0
    assert summary(out)["done"] == 6
    assert json.loads((out / "prior.json").read_text())["prior"]["lam"] == 0.5
    assert not (out / "previews" / "frame_0000.png").exists()  # made with the old parameters: removed


@pytest.mark.numerics
def test_workers_match_a_single_process(dataset, tmp_path):
    one, two = tmp_path / "one", tmp_path / "two"
    assert main(["prior", "--data", str(dataset), "--out", str(one), "--prior.seed", "3"]) == 0
    assert main(["prior", "--data", str(dataset), "--out", str(two), "--prior.seed", "3", "--workers", "2"]) == 0
    assert summary(two)["done"] == 6 and summary(two)["unreadable"] == 4
    for i in (0, 1, 2, 3, 8, 9):
        a, b = read_prior(one, f"frame_{i:04d}"), read_prior(two, f"frame_{i:04d}")
        # worker processes run with their own thread count: equal within the contract's tolerance, not bits
        np.testing.assert_allclose(a[0], b[0], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(a[1], b[1], rtol=1e-5, atol=1e-6)


def test_bad_arguments(dataset, tmp_path, capsys):
    out = str(tmp_path / "x")
    assert main(["prior", "--data", str(dataset), "--out", out, "--prior.lamda", "1"]) == 2
    assert "Option 'lamda' is not accepted" in capsys.readouterr().err
    assert main(["prior", "--data", str(dataset), "--out", out, "--prior.e_max", "0.01"]) == 2
    assert "'e_max'" in capsys.readouterr().err
    assert main(["prior", "--data", str(dataset), "--out", out, "--prior", "nope"]) == 2
    assert "nope" in capsys.readouterr().err
    assert main(["prior", "--data", str(tmp_path), "--out", out]) == 2
    assert "manifest" in capsys.readouterr().err


def test_a_prior_run_without_a_valid_frame_exits_non_zero_with_the_reasons(tmp_path, capsys):
    root = write_set(tmp_path / "flat", [(np.zeros((240, 320, 3), np.uint8), np.zeros((240, 320)))] * 3, QVGA)
    assert main(["prior", "--data", str(root), "--out", str(tmp_path / "p")]) == 2
    captured = capsys.readouterr()
    assert "0 valid" in captured.out and "no_valid_depth" in captured.err
