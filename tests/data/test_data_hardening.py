"""Hardening of the data layer: data inside its root, validation before compute, priors that cannot go
stale or mixed, runs that produce nothing fail, and the smaller holes (one test per item, each with the
case that used to pass silently)."""

import json
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest
from rgbd_fixtures import NATIVE, write_set
from stage1_fixtures import make_traversal

from gaft.cli import main
from gaft.data.forent_datamodule import ForEntDataModule
from gaft.data.hazard import HazardManifest, ManifestError
from gaft.data.hazard_datamodule import HazardDataModule
from gaft.data.index import index_folder
from gaft.data.prior_job import NothingProducedError, PriorCacheError, compute_priors
from gaft.data.rgbd import DatasetError, TraversalSet, load_camera, read_depth
from gaft.io import atomic_write
from gaft.priors import Proximity
from gaft.priors.cache import LOCK_FILE, PriorLock

pytestmark = pytest.mark.filterwarnings("ignore::gaft.backbone.RandomInitWarning")


def _hazard_set(root, rows=None):
    """Two positives of two scenarios and two normals; ``rows`` replaces the manifest lines."""
    (root / "img").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for name in ("a", "b", "c", "d"):
        cv2.imwrite(str(root / "img" / f"{name}.png"), rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))
    rows = rows or ["img/a.png,1,log,", "img/b.png,1,protrusion,", "img/c.png,0,,", "img/d.png,0,,"]
    (root / "manifest.csv").write_text("path,label,scenario,frame_id\n" + "\n".join(rows) + "\n")
    return root


def _problems(error):
    return [str(p) for p in error.problems]


# 3. data stays inside its root ----------------------------------------------------------------


def test_paths_leaving_the_root_are_refused_with_their_line(tmp_path):
    root = make_traversal(tmp_path / "set", frames=4, sequences=2)
    outside = tmp_path / "store"
    outside.mkdir()
    for name in ("x", "y", "z"):
        (outside / f"{name}.png").write_bytes((root / "rgb" / "f000.png").read_bytes())
    (outside / "cam.json").write_text((root / "camera.json").read_text())
    os.symlink(outside / "x.png", root / "rgb" / "link.png")
    os.symlink(outside, root / "shared")
    (root / "manifest.csv").write_text(
        "rgb,depth,sequence,camera\n"
        "rgb/f000.png,depth/f000.npy,seq0,\n"  # 2: fine
        f"{outside / 'x.png'},depth/f001.npy,seq0,\n"  # 3: absolute
        "../store/y.png,depth/f002.npy,seq1,\n"  # 4: '..' out of the root
        "rgb/link.png,depth/f003.npy,seq1,\n"  # 5: a file symlinked out
        "rgb/../rgb/f001.png,depth/f001.npy,seq1,../store/cam.json\n"  # 6: '..' that stays inside; camera out
        "shared/z.png,depth/f002.npy,seq1,\n"  # 7: a folder symlinked out
    )
    with pytest.raises(DatasetError) as info:
        TraversalSet(root)
    text = str(info.value)
    for line, column, why in ((3, "rgb", "absolute"), (4, "rgb", "'..'"), (5, "rgb", "symlink"),
                              (6, "camera", "'..'"), (7, "rgb", "symlink")):
        assert any(f"line {line}: {column} path" in t and why in t for t in text.splitlines()), (line, text)
    assert "line 2:" not in text and "line 6: rgb" not in text and "--allow_outside_root" in text
    dataset = TraversalSet(root, allow_outside_root=True)  # a shared image store, on purpose
    assert len(dataset) == 6 and dataset.frame(1).rgb.shape == (224, 224, 3)
    dm = ForEntDataModule(str(root), Proximity(), batch_size=2, val_frac=0.0, split_seed=0, allow_outside_root=True)
    dm.setup()
    assert len(dm.train_set) == 6

    hazard = _hazard_set(tmp_path / "hz")
    (outside / "e.png").write_bytes((hazard / "img" / "a.png").read_bytes())
    (hazard / "manifest.csv").write_text(
        "path,label,scenario\nimg/a.png,1,log\n../store/e.png,1,protrusion\nimg/c.png,0,\n"
        f"{outside / 'e.png'},0,\n")
    with pytest.raises(ManifestError) as info:
        HazardManifest.load(hazard)
    problems = _problems(info.value)
    assert any(p.startswith(f"{hazard / 'manifest.csv'}:3: path '../store/e.png' leaves the root") for p in problems)
    assert any(":5: path" in p and "absolute" in p for p in problems)
    assert len(HazardManifest.load(hazard, allow_outside_root=True)) == 4
    dm = HazardDataModule(str(hazard), variants=0, allow_outside_root=True)
    dm.setup()
    assert len(dm.rows) == 4


def test_files_are_written_with_the_umask(tmp_path):
    old = os.umask(0o027)
    try:
        assert oct(atomic_write(tmp_path / "a.txt", "x").stat().st_mode & 0o777) == oct(0o640)
        os.umask(0o002)
        assert oct(atomic_write(tmp_path / "b.txt", "x").stat().st_mode & 0o777) == oct(0o664)  # was 0600
    finally:
        os.umask(old)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt", "b.txt"]  # no temporary file left


# 4. validate everything before compute ---------------------------------------------------------


def test_truncated_images_and_ids_colliding_with_variants_are_reported_before_extraction(tmp_path):
    root = _hazard_set(tmp_path / "hz")
    cv2.imwrite(str(root / "img" / "e.jpg"), np.full((48, 64, 3), 90, np.uint8))
    for name in ("b.png", "e.jpg"):  # cut in half: the header is intact, the end is missing
        data = (root / "img" / name).read_bytes()
        (root / "img" / name).write_bytes(data[: len(data) // 2])
    (root / "manifest.csv").write_text("path,label,scenario\nimg/a.png,1,log\nimg/b.png,1,protrusion\n"
                                       "img/c.png,0,\nimg/e.jpg,0,\nimg/d.png,0,\n")
    with pytest.raises(ManifestError) as info:
        HazardManifest.load(root)
    problems = _problems(info.value)
    assert any(":3: file 'img/b.png' is not a readable image" in p and "truncated" in p for p in problems), problems
    assert any(":5: file 'img/e.jpg'" in p and "truncated" in p for p in problems), problems

    root = _hazard_set(tmp_path / "ids", rows=["img/a.png,1,log,a", "img/b.png,1,protrusion,b",
                                               "img/c.png,0,,a#aug03", "img/d.png,0,,d"])
    assert len(HazardManifest.load(root)) == 4  # the manifest itself is fine
    dm = HazardDataModule(str(root), variants=4)
    with pytest.raises(ManifestError) as info:
        dm.setup()
    (problem,) = _problems(info.value)
    assert problem.startswith(f"{root / 'manifest.csv'}:4: frame_id 'a#aug03' is the id of variant 3 of frame 'a' "
                              "(line 2)")
    HazardDataModule(str(root), variants=3).setup()  # variants 0-2 of 'a' do not collide


# 5. priors that cannot go stale or mixed ------------------------------------------------------


@pytest.fixture
def traversal(tmp_path):
    return make_traversal(tmp_path / "set", frames=4, sequences=2)


def test_a_frame_whose_inputs_changed_is_refused_or_recomputed(traversal, tmp_path, capsys):
    out = tmp_path / "prior"
    assert main(["prior", "--data", str(traversal), "--out", str(out)]) == 0
    record = json.loads((out / "prior.json").read_text())
    assert record["format"] == 2 and len(record["data"]["manifest_sha256"]) == 64
    before = np.load(out / "f001.npz")["prior"]

    depth = traversal / "depth" / "f001.npy"
    stat = depth.stat()
    os.utime(depth, ns=(stat.st_atime_ns, stat.st_mtime_ns + 10**9))  # touched (a copy): same content
    assert main(["prior", "--data", str(traversal), "--out", str(out)]) == 0
    assert json.loads((out / "summary.json").read_text())["skipped"] == 4
    index = json.loads((out / "inputs.json").read_text())["frames"]
    assert index["f001"]["inputs"]["mtime_ns"] == stat.st_mtime_ns + 10**9  # recorded: the next run needs no hash

    np.save(depth, 2 * np.load(depth))  # same size, other depth: today its old prior was kept
    os.utime(depth, ns=(stat.st_atime_ns, stat.st_mtime_ns + 2 * 10**9))
    assert main(["prior", "--data", str(traversal), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "1 of 4 frames" in err and "manifest.csv, line 3: frame f001" in err and "--overwrite" in err
    with pytest.raises(DatasetError, match=r"line 3: frame f001: depth file .*f001\.npy has changed"):
        ForEntDataModule(str(traversal), Proximity(), batch_size=2, val_frac=0.0, split_seed=0,
                         prior_cache=str(out)).setup()
    assert main(["prior", "--data", str(traversal), "--out", str(out), "--overwrite", "true"]) == 0
    assert not np.array_equal(np.load(out / "f001.npz")["prior"], before)
    ForEntDataModule(str(traversal), Proximity(), batch_size=2, val_frac=0.0, split_seed=0,
                     prior_cache=str(out)).setup()


def test_a_prior_cache_of_other_data_or_format_is_refused(traversal, tmp_path):
    out = tmp_path / "prior"
    compute_priors(traversal, out, Proximity(), progress=False)
    other = make_traversal(tmp_path / "other", frames=5, sequences=2, seed=1)  # the same ids and one more
    dm = ForEntDataModule(str(other), Proximity(), batch_size=2, val_frac=0.0, split_seed=0, prior_cache=str(out))
    with pytest.raises(DatasetError) as info:
        dm.setup()
    text = str(info.value)
    assert "made from another data set" in text and str(traversal.resolve() / "manifest.csv") in text
    assert str(other / "manifest.csv") in text
    with pytest.raises(PriorCacheError, match="4 of 5 frames .* have changed"):  # gaft prior refuses it too
        compute_priors(other, out, Proximity(), progress=False)

    record = json.loads((out / "prior.json").read_text())
    (out / "prior.json").write_text(json.dumps({**record, "format": 1}))  # a folder of an older gaft
    with pytest.raises(DatasetError, match="format 1.*--overwrite true"):
        ForEntDataModule(str(traversal), Proximity(), batch_size=2, val_frac=0.0, split_seed=0,
                         prior_cache=str(out)).setup()
    with pytest.raises(PriorCacheError, match="format 1"):
        compute_priors(traversal, out, Proximity(), progress=False)
    assert compute_priors(traversal, out, Proximity(), overwrite=True, progress=False)["done"] == 4


def test_two_writers_on_one_prior_folder_are_serialised(traversal, tmp_path):
    out = tmp_path / "prior"
    compute_priors(traversal, out, Proximity(), progress=False)
    with PriorLock(out):  # a run still writing (with lam 0.3)
        with pytest.raises(PriorCacheError) as info:  # today: its frames deleted and 0.5 mixed in
            compute_priors(traversal, out, Proximity(lam=0.5), overwrite=True, progress=False)
        assert str(out / LOCK_FILE) in str(info.value) and f"pid {os.getpid()}" in str(info.value)
        with pytest.raises(DatasetError, match="being written by 'gaft prior'"):
            ForEntDataModule(str(traversal), Proximity(), batch_size=2, val_frac=0.0, split_seed=0,
                             prior_cache=str(out)).setup()
    assert json.loads((out / "prior.json").read_text())["prior"]["lam"] == 0.3
    # a writer that died holding the lock blocks nobody
    code = f"from gaft.priors.cache import PriorLock; PriorLock({str(out)!r}).acquire(); import os; os._exit(0)"
    subprocess.run([sys.executable, "-c", code], check=True)
    assert compute_priors(traversal, out, Proximity(lam=0.5), overwrite=True, progress=False)["done"] == 4
    assert json.loads((out / "prior.json").read_text())["prior"]["lam"] == 0.5


# 6. runs that produce nothing fail ------------------------------------------------------------


def test_a_prior_run_without_a_valid_frame_fails_with_the_reasons_and_a_hint(tmp_path, capsys):
    traversal = make_traversal(tmp_path / "set", frames=4, sequences=2)
    rng = np.random.default_rng(0)
    for path in (traversal / "depth").glob("*.npy"):  # millimetres (with a sensor's 5 mm noise) written as metres
        depth = np.load(path)
        np.save(path, np.where(depth > 0, 1000 * depth + rng.normal(0, 5, depth.shape), 0).astype(np.float32))
    with pytest.raises(NothingProducedError) as info:
        compute_priors(traversal, tmp_path / "prior", Proximity(), progress=False)
    error = info.value
    assert isinstance(error, DatasetError) and sum(error.reasons.values()) == 4
    assert "0 of 4" in str(error) and "millimetres stored as metres: check depth_scale" in str(error)
    summary = json.loads((tmp_path / "prior" / "summary.json").read_text())
    assert summary["valid_frames"] == 0 and summary["median_depth_m"] > 50 and summary["hints"]
    assert main(["prior", "--data", str(traversal), "--out", str(tmp_path / "prior")]) != 0  # today: 0
    assert "check depth_scale" in capsys.readouterr().err

    assert main(["data", "check", str(traversal), "--sample", "2"]) == 1
    out = capsys.readouterr().out
    assert "sample of 2 frames: 2 readable, 0 with a valid prior" in out and "millimetres stored as metres" in out
    assert "valid depth range" in out and "failures by reason:" in out


def test_data_check_prints_statistics_and_camera_sanity(tmp_path, capsys):
    traversal = make_traversal(tmp_path / "set", frames=4, sequences=2)
    camera = json.loads((traversal / "camera.json").read_text())
    assert main(["data", "check", str(traversal)]) == 0
    out = capsys.readouterr().out
    assert "4 frames, 2 sequence(s)" in out and "sample of 4 frames: 4 readable, 4 with a valid prior" in out
    assert "valid depth: " in out and "warning" not in out

    path = traversal / "camera.json"
    path.write_text(json.dumps({**camera, "cx": 400.0, "distortion": [0.1, 0.0]}))  # accepted silently today
    assert main(["data", "check", str(traversal), "--sample", "0"]) == 0
    out = capsys.readouterr().out
    assert "unknown key(s) 'distortion'" in out and "principal point (cx, cy) = (400, 111.5) lies outside" in out
    k = [camera["fx"], 0, camera["cx"], 0, camera["fy"], camera["cy"], 0, 0, 1]
    bad = {"width": 224, "height": 224, "depth_scale": 0.0001}
    for extra, message in (({"K": k[:6] + [0, 0, 2]}, "key 'K' must be the row-major intrinsic matrix"),
                           ({"K": k, "fx": camera["fx"] + 1}, "key 'fx' = 201.0 contradicts K\\[0\\]\\[0\\]")):
        path.write_text(json.dumps({**bad, **extra}))
        with pytest.raises(DatasetError, match=message):
            load_camera(path)
        assert main(["data", "check", str(traversal)]) == 1
        assert "camera.json: key" in capsys.readouterr().err
    path.write_text(json.dumps({**bad, "K": k, "fx": camera["fx"]}))  # K beside the same values is fine
    assert load_camera(path).camera.fx == camera["fx"]

    hazard = _hazard_set(tmp_path / "hz")
    assert main(["data", "check", str(hazard)]) == 0
    out = capsys.readouterr().out
    assert "4 frames: 2 positives (log: 1, protrusion: 1), 2 normals" in out and "64x48x3: 4" in out


# 7. smaller holes -----------------------------------------------------------------------------


def test_adapter_json_must_agree_with_the_safetensors_header(tmp_path):
    from gaft.adapters import LoRAQKV
    from gaft.adapters.io import AdapterMismatchError, load_adapter, save_adapter
    from gaft.backbone import BackboneConfig

    config = BackboneConfig(name="tiny")
    adapter = LoRAQKV(r=2)
    adapter.inject(config.build())
    path = save_adapter(tmp_path / "a.safetensors", adapter, config)
    record = json.loads((tmp_path / "a.json").read_text())
    record["adapter"]["init_args"]["alpha"] = 4.0  # used silently today
    (tmp_path / "a.json").write_text(json.dumps(record))
    with pytest.raises(AdapterMismatchError, match=r"adapter\.init_args\.alpha: 0\.5 in the safetensors header, "
                                                   r"4\.0 in a\.json"):
        load_adapter(path, config)
    (tmp_path / "a.json").unlink()
    assert load_adapter(path, config).config()["init_args"]["alpha"] == 0.5


def test_feature_files_refuse_no_columns_complex_values_and_case_twins(tmp_path):
    from gaft.evaluation.features import FeatureFileError, FeatureTable, load_features, synthetic_feature_table

    table = synthetic_feature_table(positives={"log": 3, "protrusion": 3}, normals=6, variants=1, dim=4)
    columns = {k: getattr(table, k) for k in ("label", "scenario", "source", "is_augmented", "frame_id")}
    np.savez(tmp_path / "empty.npz", features=np.zeros((len(table), 0), np.float32), **columns)
    with pytest.raises(FeatureFileError, match=r"empty\.npz: key 'features' must have at least one column \(D >= 1\)"):
        load_features(tmp_path / "empty.npz")
    with pytest.raises(FeatureFileError, match="key 'features' must be a real float array.*complex"):
        FeatureTable(features=table.features.astype(np.complex64), **columns)
    with pytest.raises(FeatureFileError) as info:
        FeatureTable(features=table.features, **{**columns, "label": columns["label"].astype(np.float64)})
    assert "in row(s) " not in str(info.value) and "not stored as integers" in str(info.value)
    scenario = np.where(columns["scenario"] == "protrusion", "Log", columns["scenario"])
    with pytest.raises(FeatureFileError, match="'Log', 'log' differ only in case"):
        FeatureTable(features=table.features, **{**columns, "scenario": scenario})


def test_scenarios_differing_only_in_case_are_refused(tmp_path):
    root = _hazard_set(tmp_path / "hz", rows=["img/a.png,1,log,", "img/b.png,1,Log,", "img/c.png,0,,",
                                              "img/d.png,0,,"])
    with pytest.raises(ManifestError) as info:  # today: two scenarios, 'Log' and 'log'
        HazardManifest.load(root)
    assert _problems(info.value) == [f"{root / 'manifest.csv'}:3: scenario 'Log' differs from 'log' (line 2) only "
                                     "in case; spell each scenario one way (LOSO would hold them out as two "
                                     "scenarios)"]


def test_garbage_npy_files_are_named_for_what_they_are(tmp_path):
    from gaft.data.rgbd import DepthEncoding, FrameError
    from gaft.evaluation.features import FeatureFileError, load_features
    from gaft.priors.cache import read_prior

    garbage = tmp_path / "d.npy"
    garbage.write_bytes(b"\x00\x01 not a numpy file")
    with pytest.raises(FrameError, match="not a NumPy file: it starts with") as info:
        read_depth(garbage, DepthEncoding())
    assert "pickle" not in str(info.value)  # today: "Cannot load file containing pickled data"
    np.save(tmp_path / "objects.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(FrameError, match="holds Python objects"):
        read_depth(tmp_path / "objects.npy", DepthEncoding())
    (tmp_path / "f.npz").write_bytes(b"garbage!")
    with pytest.raises(FeatureFileError, match="not a NumPy file") as info:
        load_features(tmp_path / "f.npz")
    assert "pickle" not in str(info.value)
    np.save(tmp_path / "x.npy", np.ones(3))
    with pytest.raises(FeatureFileError, match=r"a single \.npy array, expected an \.npz archive"):
        load_features(tmp_path / "x.npy")
    (tmp_path / "f0.npz").write_bytes(b"")
    with pytest.raises(ValueError, match="prior file .*f0.npz is not readable: the file is empty"):
        read_prior(tmp_path, "f0")


def test_index_refuses_one_folder_for_rgb_and_depth(tmp_path, capsys):
    write_set(tmp_path, [np.ones((224, 224))], NATIVE)
    with pytest.raises(DatasetError, match="are the same folder"):
        index_folder(tmp_path, rgb_dir="rgb", depth_dir="rgb")  # today: every PNG paired with itself
    with pytest.raises(DatasetError, match="are nested"):
        index_folder(tmp_path, rgb_dir=".", depth_dir="depth")
    (tmp_path / "manifest.csv").unlink()
    assert main(["data", "index", str(tmp_path), "--rgb_dir", "rgb", "--depth_dir", "rgb"]) == 1
    assert "same folder" in capsys.readouterr().err and not (tmp_path / "manifest.csv").exists()
