import csv
import hashlib
import json
import time

import cv2
import numpy as np
import pytest
from synth_fixtures import tiny_dataset

from gaft.data.synth import generate, hazard_counts, hazard_plan, settings_for, write_previews
from gaft.data.synth.corpus import SequenceSpec, render_sequence, sense_depth
from gaft.data.synth.generate import VERSION, counts
from gaft.data.synth.raycast import NEAR, ground_hit, pairs
from gaft.data.synth.scene import Ground
from gaft.data.synth.textures import textures
from gaft.priors.geometry import plane_from_pose


@pytest.fixture(scope="session")
def tiny(tmp_path_factory):
    start = time.perf_counter()
    root = tiny_dataset(tmp_path_factory)
    print(f"\ntiny synthetic dataset generated in {time.perf_counter() - start:.1f} s")
    return root


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.reader(f))


def _sha(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_traversal_format(tiny):
    root = tiny / "traversal"
    rows = _rows(root / "manifest.csv")
    assert rows[0] == ["rgb", "depth", "sequence"]
    assert len(rows) - 1 == 24
    assert len({r[2] for r in rows[1:]}) >= 3
    cam = json.loads((root / "camera.json").read_text())
    assert set(cam) == {"fx", "fy", "cx", "cy", "width", "height", "depth_scale", "depth_max"}
    assert (cam["width"], cam["height"], cam["depth_scale"], cam["depth_max"]) == (640, 480, 0.001, None)
    for rgb_rel, depth_rel, _ in rows[1:]:
        assert rgb_rel.startswith("rgb/") and depth_rel.startswith("depth/") and rgb_rel.endswith(".png")
        rgb = cv2.imread(str(root / rgb_rel), cv2.IMREAD_UNCHANGED)
        depth = cv2.imread(str(root / depth_rel), cv2.IMREAD_UNCHANGED)
        assert rgb.dtype == np.uint8 and rgb.shape == (480, 640, 3)
        assert depth.dtype == np.uint16 and depth.shape == (480, 640)
        valid = depth[depth > 0]
        # Millimetres: the nearest ground is ~0.4-1 m away, and nothing valid beyond the 7 m range.
        assert 300 < np.percentile(valid, 1) < 1500 and valid.max() <= 7100
        assert 0.3 < valid.size / depth.size < 0.97  # holes, sky and out-of-range are invalid
        assert (depth[:5] == 0).mean() > 0.5  # the top rows see sky or far trunks: mostly invalid
    gt = _rows(root / "ground_truth.csv")
    assert gt[0] == ["rgb", "sequence", "height", "pitch", "roll", "nx", "ny", "nz", "offset"]
    assert [r[0] for r in gt[1:]] == [r[0] for r in rows[1:]]


def test_ground_truth_plane_matches_depth(tiny):
    """Back-projected lowest rows lie on the recorded plane (the sidecar agrees with the depth)."""
    root = tiny / "traversal"
    cam = json.loads((root / "camera.json").read_text())
    gt = list(csv.DictReader(open(root / "ground_truth.csv")))
    for row in gt:
        depth = cv2.imread(str(root / row["rgb"].replace("rgb/", "depth/")), cv2.IMREAD_UNCHANGED)
        v, u = np.mgrid[410:480, 96:544]  # the seed rows of the 448 bottom-centre crop
        d = depth[410:480, 96:544].astype(np.float64) * cam["depth_scale"]
        ok = d > 0
        p = np.stack([(u[ok] - cam["cx"]) / cam["fx"] * d[ok], (v[ok] - cam["cy"]) / cam["fy"] * d[ok], d[ok]], 1)
        n = np.array([float(row[k]) for k in ("nx", "ny", "nz")])
        residual = p @ n + float(row["offset"])
        assert ok.sum() > 5000
        assert np.median(np.abs(residual)) < 0.003, row["rgb"]
        assert np.percentile(np.abs(residual), 99) < 0.012, row["rgb"]
        # And the plane follows from the recorded height, pitch and roll.
        plane = plane_from_pose(float(row["height"]), float(row["pitch"]), float(row["roll"]))
        np.testing.assert_allclose(plane.normal, n, atol=1e-5)
        assert plane.offset == pytest.approx(float(row["offset"]))
        assert 0.3 <= float(row["height"]) <= 0.5 and 10 <= float(row["pitch"]) <= 25 and abs(float(row["roll"])) <= 5


def test_hazard_format(tiny):
    root = tiny / "hazard"
    rows = _rows(root / "manifest.csv")
    assert rows[0] == ["path", "label", "scenario", "sequence", "frame_id"]
    body = [dict(zip(rows[0], r)) for r in rows[1:]]
    expected = hazard_counts(0.06)
    for scenario in ("log", "protrusion"):
        pos = [r for r in body if r["scenario"] == scenario]
        assert len(pos) == expected[scenario]["frames"]
        assert len({r["sequence"] for r in pos}) == expected[scenario]["runs"]
        assert all(r["label"] == "1" and r["sequence"].startswith(f"{scenario}_r") for r in pos)
    normals = [r for r in body if r["label"] == "0"]
    assert len(normals) == expected["normal"]["frames"] and all(r["scenario"] == "" for r in normals)
    assert {r["label"] for r in body} == {"0", "1"}
    assert len({r["frame_id"] for r in body}) == len(body) == len({r["path"] for r in body})
    for r in body:
        assert r["path"] == f"images/{r['frame_id']}.png"
        img = cv2.imread(str(root / r["path"]), cv2.IMREAD_UNCHANGED)
        assert img.dtype == np.uint8 and img.shape == (360, 480, 3)
    boxes = list(csv.DictReader(open(root / "boxes.csv")))
    positives = {r["frame_id"] for r in body if r["label"] == "1"}
    assert {b["frame_id"] for b in boxes} == positives
    for b in boxes:
        x0, y0, x1, y1 = (int(b[k]) for k in ("x0", "y0", "x1", "y1"))
        assert 0 <= x0 <= x1 < 480 and 0 <= y0 <= y1 < 360
        assert y1 > 180  # a hazard within a few metres lies in the lower half of the image
    cam = json.loads((root / "camera.json").read_text())
    trav = json.loads((tiny / "traversal" / "camera.json").read_text())
    assert cam["fx"] != trav["fx"] and (cam["width"], cam["height"]) == (480, 360)


def test_nuisance_cues_differ_by_scenario(tiny):
    """Log sessions are brighter and warmer than protrusion sessions: a shortcut exists."""
    root = tiny / "hazard"
    body = list(csv.DictReader(open(root / "manifest.csv")))

    def stats(scenario):
        imgs = [cv2.imread(str(root / r["path"])).astype(np.float64) for r in body if r["scenario"] == scenario]
        means = np.array([im.reshape(-1, 3).mean(0) for im in imgs])  # BGR
        return means.sum(1).mean(), (means[:, 2] / means[:, 0]).mean()

    (bright_log, warm_log), (bright_prot, warm_prot) = stats("log"), stats("protrusion")
    assert bright_log > bright_prot and warm_log > warm_prot


@pytest.mark.parametrize("scale", [1.0, 0.2, 0.06, 0.001])
def test_hazard_counts(scale):
    c = hazard_counts(scale)
    if scale == 1.0:
        assert c["log"] == {"runs": 29, "frames": 67}
        assert c["protrusion"] == {"runs": 11, "frames": 57}
        assert c["normal"]["frames"] == 2817
    if scale == 0.2:
        assert (c["log"]["runs"], c["log"]["frames"]) == (6, 13)
        assert (c["protrusion"]["runs"], c["protrusion"]["frames"]) == (2, 11)
        assert c["normal"]["frames"] == 563
    for name in ("log", "protrusion"):
        assert 2 <= c[name]["runs"] <= c[name]["frames"] and c[name]["frames"] >= 2
    assert c["normal"]["frames"] >= 10
    plan = hazard_plan(scale, seed=3)
    for name in ("log", "protrusion"):
        runs = [s for s in plan if s.kind == name]
        assert len(runs) == c[name]["runs"] and sum(s.n_frames for s in runs) == c[name]["frames"]
        assert min(s.n_frames for s in runs) >= 1
    assert sum(s.n_frames for s in plan if s.kind == "normal") == c["normal"]["frames"]
    with pytest.raises(ValueError, match="scale"):
        hazard_counts(0)


def test_paper_counts_and_presets():
    c = counts(settings_for("paper"))
    assert c["traversal"]["frames"] == 3000
    assert sum(c["hazard"]["log"]["frames_per_run"]) == 67 and len(c["hazard"]["log"]["frames_per_run"]) == 29
    assert np.mean(c["hazard"]["protrusion"]["frames_per_run"]) == pytest.approx(57 / 11)
    small = counts(settings_for("small"))
    assert small["traversal"]["frames"] == 300 and small["hazard"]["normal"]["frames"] == 563
    assert counts(settings_for("tiny", traversal_frames=30))["traversal"]["frames"] == 30
    with pytest.raises(ValueError, match="unknown preset"):
        settings_for("huge")


def test_same_seed_same_bytes_other_seed_differs(tiny, tmp_path):
    """Re-rendering sequences of the tiny set in this process gives the pool's files bit for bit."""
    for spec, sub in ((SequenceSpec("traversal", "traversal", 1, 8), "traversal"),
                      (SequenceSpec("hazard", "protrusion", 0, hazard_plan(0.06, 0)[2].n_frames), "hazard")):
        for seed, folder in ((0, tmp_path / "a"), (1, tmp_path / "b")):
            for d in ("traversal/rgb", "traversal/depth", "hazard/images"):
                (folder / d).mkdir(parents=True, exist_ok=True)
            render_sequence(folder, spec, seed, resume=False, only={0})  # one frame: enough, and cheap
        rel = ("rgb/" if sub == "traversal" else "images/") + spec.frame_stem(0) + ".png"
        assert _sha(tmp_path / "a" / sub / rel) == _sha(tiny / sub / rel)
        assert _sha(tmp_path / "b" / sub / rel) != _sha(tiny / sub / rel)
        if sub == "traversal":
            drel = "depth/" + spec.frame_stem(0) + ".png"
            assert _sha(tmp_path / "a" / sub / drel) == _sha(tiny / sub / drel)


def test_resume_refuse_overwrite(tiny, tmp_path):
    meta = json.loads((tiny / "synth.json").read_text())
    start = time.perf_counter()
    assert generate(tiny, preset="tiny", progress=False) == meta  # complete: nothing is redone
    assert time.perf_counter() - start < 2
    with pytest.raises(FileExistsError, match="other settings"):
        generate(tiny, preset="tiny", seed=5, progress=False)
    other = tmp_path / "busy"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    with pytest.raises(FileExistsError, match="not empty"):
        generate(other, preset="tiny", progress=False)


def test_tiny_is_fast_enough(tiny):
    meta = json.loads((tiny / "synth.json").read_text())
    print(f"\ntiny: {meta['elapsed_s']} s, {meta['frames_per_s']} frames/s")
    assert meta["elapsed_s"] < 40  # about 5 s on 2 free cores; loose because test machines are shared
    assert meta["counts"]["traversal"] == {"frames": 24, "sequences": 3}
    assert meta["version"] == VERSION == 2 and meta["seed"] == 0 and meta["preset"] == "tiny"


def test_previews(tiny, tmp_path):
    written = write_previews(tiny, 4, tile_width=160)
    assert set(written) == {"traversal", "hazard"}
    sheet = cv2.imread(str(written["traversal"]))
    assert sheet.shape == (240, 640, 3)  # 4 frames × (RGB, depth) = 8 tiles in rows of 4
    assert cv2.imread(str(written["hazard"])).shape[1] == 640


def test_cli_synth(tiny, capsys):
    from gaft.cli import main

    assert main(["synth", "--out", str(tiny), "--preset", "tiny"]) == 0
    assert '"preset": "tiny"' in capsys.readouterr().out
    assert main(["synth", "--out", str(tiny), "--preset", "tiny", "--seed", "9"]) == 2
    assert "refusing to write" in capsys.readouterr().err


def test_texture_lookup_reads_the_mip_level():
    """Texel (floor(u / texel) >> l) mod side of level l, negative coordinates included; footprint picks l."""
    tex = textures().bark
    rng = np.random.default_rng(0)
    i, j = rng.integers(-3000, 3000, (2, 4000))
    u, v = ((i + 0.5) * tex.texel).astype(np.float32), ((j + 0.5) * tex.texel).astype(np.float32)  # texel centres
    level = rng.integers(0, tex.levels, 4000)
    expected = np.empty(4000, np.float32)
    for lvl in range(tex.levels):
        side = tex.size >> lvl
        image = tex.data[0, tex.offsets[lvl]:tex.offsets[lvl] + side * side].reshape(side, side)
        sel = level == lvl
        expected[sel] = image[(j[sel] >> lvl) % side, (i[sel] >> lvl) % side]
    np.testing.assert_array_equal(tex.sample(u, v, level=level + 0.7), expected)  # the fraction is ignored
    footprint = tex.texel * 2.0 ** level * 1.5  # between 2^l and 2^(l+1) texels: level l
    np.testing.assert_array_equal(tex.sample(u, v, footprint), expected)
    np.testing.assert_array_equal(tex.sample(u, v, tex.texel * 0.3), tex.sample(u, v))  # sub-texel: level 0
    litter = textures().litter
    rgb = litter.sample(u * 0.4, v * 0.4, level=level)
    assert rgb.shape == (3, 4000) and rgb.dtype == np.float32 and 0 < rgb.min() and rgb.max() < 1


def test_pairs_enumerate_rectangles():
    rect = np.array([[2, 1, 4, 2], [-1, -1, -1, -1], [0, 0, 0, 0], [9, 3, 9, 4]])
    pix, area = pairs(rect, width=10)
    assert area.tolist() == [6, 0, 1, 2]
    assert pix.tolist() == [12, 13, 14, 22, 23, 24, 0, 39, 49]


def test_ground_hit_plane_shortcut_and_march():
    """Corridor rays take the exact plane hit; others march the bumps: both agree with a fine search."""
    ground = Ground(gx=0.05, gy=-0.03, amp=np.array([0.04, 0.03]), kx=np.array([2.0, 0.7]), ky=np.array([1.1, -2.3]),
                    phase=np.array([0.3, 1.9]))
    origin = np.array([0.5, 0.1, 0.05 * 0.5 - 0.03 * 0.1 + 0.4])
    # Not grazing: at a few degrees the 7 march samples can step over a bump (a far, foreshortened miss).
    yaw, pitch = np.meshgrid(np.radians(np.linspace(-85, 85, 19)), np.radians(np.linspace(4, 40, 10)))
    D = np.stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), -np.sin(pitch)]).reshape(3, -1)
    t = ground_hit(ground, origin, D.astype(np.float32))

    def above(tt):  # height of o + t·d above the ground, float64; tt: [..., n]
        x, y, z = (origin[i] + tt * D[i] for i in range(3))
        return z - ground.elevation(x, y)

    ts = np.linspace(NEAR, 30.0, 4001)
    first = np.argmax(above(np.repeat(ts[:, None], D.shape[1], 1)) <= 0, axis=0)  # first sample under the ground
    lo, hi = ts[first - 1], ts[first]
    for _ in range(40):  # bisection to float64 precision
        mid = 0.5 * (lo + hi)
        under = above(mid) <= 0
        lo, hi = np.where(under, lo, mid), np.where(under, mid, hi)
    hit_y = origin[1] + hi * D[1]
    ok = first > 0
    planar, bumpy = ok & (np.abs(hit_y) < ground.flat), ok & (np.abs(hit_y) > ground.flat + ground.ramp)
    assert planar.sum() >= 10 and bumpy.sum() >= 10
    np.testing.assert_allclose(t[planar], hi[planar], rtol=1e-5)
    np.testing.assert_allclose(t[bumpy], hi[bumpy], rtol=2e-3)


def test_depth_sensor_model():
    """σ = 1 mm + 2.5 mm·z², dropouts at depth jumps, beyond range and in the sky; one seed, one frame."""
    z = np.full((240, 320), 2.0, np.float32)
    z[:, 200:] = 4.0  # a 2 m depth step at column 200
    z[:20] = np.inf  # sky
    z[20:40] = 7.8  # beyond the 7 m range
    mm = sense_depth(z, np.zeros(z.shape, np.int8), np.random.default_rng(3))
    np.testing.assert_array_equal(mm, sense_depth(z, np.zeros(z.shape, np.int8), np.random.default_rng(3)))
    assert mm.dtype == np.uint16 and (mm[:40] == 0).all()
    assert (mm[40:, 199:201] == 0).all()  # both sides of the step
    near = mm[40:, :190].astype(np.float64)
    valid = near[near > 0]
    assert 0.75 < valid.size / near.size < 0.995  # dropout blobs and speckle, not more
    assert abs(valid.mean() - 2000) < 1.0 and 10.0 < valid.std() < 12.0  # σ = 1 + 2.5·4 = 11 mm
    far = mm[40:, 210:].astype(np.float64)
    assert 40.0 < far[far > 0].std() < 43.0  # σ = 1 + 2.5·16 = 41 mm
