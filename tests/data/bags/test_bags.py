"""From robot logs to datasets: bags written with rosbags' own writers, imported and compared with what was written."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from bag_fixtures import SIZE, TOPICS, K, camera_info, record, typestore, write_messages

from gaft.cli import main
from gaft.data.bags import BagError
from gaft.data.bags.events import (
    EventsError,
    activity_onsets,
    check_events,
    normal_members,
    read_events,
    value_changes,
    window_members,
)
from gaft.data.bags.hazard_set import HazardSetConfig, ProposeConfig, build_hazard_set, propose_events
from gaft.data.bags.import_bag import BagImportConfig, import_bags
from gaft.data.bags.sync import NS, first_of_each_stamp, pair_nearest, parse_seconds, stamp_text, subsample
from gaft.data.hazard import HazardManifest

MS = 1_000_000


# pure functions ------------------------------------------------------------------------------------------


def test_stamps_round_trip_through_text_exactly():
    for ns in (0, 1, 999_999_999, 1_700_000_000_123_456_789, 12 * NS):
        assert parse_seconds(stamp_text(ns)) == ns
    assert stamp_text(1_700_000_000_000_000_007) == "1700000000.000000007"
    assert parse_seconds("12.5") == 12_500_000_000 and parse_seconds(" 3 ") == 3 * NS
    for bad in ("", "nan", "inf", "12s", "1,5"):
        with pytest.raises(ValueError):
            parse_seconds(bad)


def test_pairing_is_mutual_nearest_within_tolerance():
    a = np.array([0, 100, 200, 300, 400]) * MS
    b = np.array([3, 98, 260, 402]) * MS  # 260 is 60 ms from 200 and 40 ms from 300: outside 20 ms
    ia, ib = pair_nearest(a, b, 20 * MS)
    assert ia.tolist() == [0, 1, 4] and ib.tolist() == [0, 1, 3]
    # shuffled input gives the same pairs, as indices into the shuffled arrays
    pa, pb = np.array([3, 0, 4, 1, 2]), np.array([2, 0, 3, 1])
    sa, sb = pair_nearest(a[pa], b[pb], 20 * MS)
    assert sorted(zip(pa[sa].tolist(), pb[sb].tolist())) == [(0, 0), (1, 1), (4, 3)]
    # a 30 Hz and a 15 Hz stream: each slow message pairs once, with its nearest fast one
    fast = np.arange(30) * 33_333_333
    slow = np.arange(15) * 66_666_667 + 2 * MS
    ia, ib = pair_nearest(fast, slow, 20 * MS)
    assert ib.tolist() == list(range(15)) and ia.tolist() == list(range(0, 30, 2))
    # one message missing leaves its partner unpaired instead of shifting every later pair
    ia, ib = pair_nearest(a, np.delete(a + 2 * MS, 2), 20 * MS)
    assert ia.tolist() == [0, 1, 3, 4] and ib.tolist() == [0, 1, 2, 3]
    assert pair_nearest(a, np.zeros(0, np.int64), 20 * MS)[0].size == 0


def test_repeated_stamps_keep_the_first_message():
    assert first_of_each_stamp(np.array([5, 1, 5, 3, 1])).tolist() == [1, 3, 0]


def test_subsampling_every_and_max_hz_under_jitter():
    rng = np.random.default_rng(0)
    stamps = np.arange(90) * 33_333_333 + rng.integers(-3 * MS, 3 * MS, 90)  # 30 Hz for 3 s, 3 ms jitter
    assert subsample(stamps, 1, 10.0).tolist() == list(range(0, 90, 3))  # exactly every third frame
    assert subsample(stamps, 2).tolist() == list(range(0, 90, 2))
    assert subsample(stamps, 2, 5.0).tolist() == list(range(0, 90, 6))
    assert subsample(stamps, 1, 100.0).tolist() == list(range(90))  # above the stream's rate: all
    with pytest.raises(ValueError, match="every"):
        subsample(stamps, 0)


def test_hazard_window_membership_is_exact():
    stamps = np.arange(201) * 100 * MS  # 0..20 s at 10 Hz
    members = window_members(stamps, 10 * NS, 2 * NS, 500 * MS)
    assert members.tolist() == list(range(80, 96))  # [8.0, 9.5] s, both ends included
    shuffled = np.random.default_rng(1).permutation(201)
    assert sorted(shuffled[window_members(stamps[shuffled], 10 * NS, 2 * NS, 500 * MS)].tolist()) == \
        list(range(80, 96))


def test_normals_keep_the_gap_and_the_spacing():
    stamps = np.arange(500) * 100 * MS  # 0..49.9 s
    events = [30 * NS, 10 * NS]
    idx, stretch = normal_members(stamps, events, 5 * NS, 1 * NS)
    t = stamps[idx]
    assert np.min(np.abs(t[:, None] - np.array(events)[None, :])) >= 5 * NS  # no normal within the gap
    assert (t[stretch == 0] // NS).tolist() == [0, 1, 2, 3, 4, 5]  # 5.0 s is exactly the gap from 10 s
    assert (t[stretch == 1] // NS).tolist() == list(range(15, 26))
    assert (t[stretch == 2] // NS).tolist() == list(range(35, 50))
    all_idx, _ = normal_members(stamps, [], 5 * NS, 2 * NS)
    assert stamps[all_idx].tolist() == [s * NS for s in range(0, 50, 2)]


def test_candidates_from_activity_and_mode_changes():
    t = np.arange(100) * 100 * MS
    active = np.zeros(100, bool)
    active[[20, 21, 22, 30, 70, 71]] = True  # bursts at 2.0 s (with a return at 3.0 s) and 7.0 s
    assert activity_onsets(t, active, 2 * NS).tolist() == [20, 70]
    assert activity_onsets(t, active, 500 * MS).tolist() == [20, 30, 70]
    modes = ["auto"] * 3 + ["manual"] * 2 + ["auto"] * 2 + ["manual"]
    assert value_changes(modes).tolist() == [3, 5, 7]
    assert value_changes(modes, "manual").tolist() == [3, 7]


def _events(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "events.csv"
    path.write_text(text)
    return path


def test_events_csv_problems_name_their_lines(tmp_path):
    path = _events(tmp_path, "bag,time,scenario,note\nrun1,12.5,log,\nrun1.bag,abc,log,\nrun1,20,,proposed\n"
                             "run1,12.5,log,again\n")
    with pytest.raises(EventsError) as err:
        read_events(path)
    text = str(err.value)
    assert "3 problem(s)" in text
    assert f"{path}:3: time 'abc' is not a number" in text
    assert f"{path}:4: empty scenario: a proposed event must be verified" in text
    assert f"{path}:5: the same event as line 2" in text
    with pytest.raises(EventsError, match=r":1: header must name bag,time,scenario \(missing: scenario"):
        read_events(_events(tmp_path, "bag,time\nrun1,3\n"))
    events = read_events(_events(tmp_path, "bag,time,scenario\nlogs/run1.bag,12.5,log\nrun2/,40,protrusion\n"
                                           "run1,30,log\n"))
    assert [(e.bag, e.time_ns, e.line) for e in events] == [("run1", 12_500_000_000, 2), ("run2", 40 * NS, 3),
                                                             ("run1", 30 * NS, 4)]
    check_events(events, ["run1", "run2"], 4 * NS, NS // 2, path)
    with pytest.raises(EventsError, match=r":3: bag 'run2' is not among the bags given \(run1\)"):
        check_events(events, ["run1"], 4 * NS, NS // 2, path)
    with pytest.raises(EventsError, match=r":4: its window overlaps that of line 2"):
        check_events(events, ["run1", "run2"], 20 * NS, NS // 2, path)
    with pytest.raises(EventsError, match="at least two scenarios"):
        check_events(events[:1], ["run1"], 4 * NS, NS // 2, path)


# bags ------------------------------------------------------------------------------------------------

@pytest.fixture
def ros():
    """Bags are written and read with rosbags, the optional extra 'ros'; without it these tests skip."""
    return pytest.importorskip("rosbags", reason="the bag tests need the optional extra 'ros' (pip install rosbags)")


needs_ros = pytest.mark.usefixtures("ros")

COLOUR_TOPIC = "/camera/color/image_raw"


def config(**kw) -> BagImportConfig:
    topics = {"rgb_topic": COLOUR_TOPIC, "depth_topic": "/camera/depth/image_rect_raw",
              "camera_info_topic": "/camera/color/camera_info"}
    return BagImportConfig(**{**topics, **kw})


def manifest(root: Path) -> list[dict]:
    with open(root / "manifest.csv", newline="") as f:
        return list(csv.DictReader(f))


def read_colour(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


CASES = [  # (ROS 2, storage, compression, colour, depth)
    (False, None, None, "rgb8", "16UC1"),
    (False, None, "bz2", "bgr8", "32FC1"),
    (False, None, "lz4", "png", "compressedDepth"),
    (False, None, None, "mono8", "16UC1_be"),
    (True, "sqlite3", None, "rgba8", "compressedDepth32"),
    (True, "sqlite3", "message", "bgra8", "16UC1"),
    (True, "mcap", None, "jpeg", "32FC1"),
    (True, "mcap", "file", "png", "compressedDepth"),
]


@needs_ros
@pytest.mark.parametrize("ros2,storage,compression,colour,depth", CASES,
                         ids=[f"ros{2 if c[0] else 1}-{c[1] or 'bag'}-{c[2] or 'raw'}-{c[3]}-{c[4]}" for c in CASES])
def test_import_gives_back_what_was_written(tmp_path, ros2, storage, compression, colour, depth):
    from gaft.data.rgbd import load_camera

    name = "run" + ("" if ros2 else ".bag")
    rec = record(tmp_path / name, ros2, colour, depth, storage=storage or "sqlite3", compression=compression,
                 drop_depth=(2,))
    root = tmp_path / "set"
    result = import_bags([tmp_path / name], root, config())
    counts = result.bags[0].counts
    assert (counts["rgb_messages"], counts["depth_messages"], counts["paired"], counts["unpaired_rgb"],
            counts["unpaired_depth"], counts["frames"]) == (6, 5, 5, 1, 0, 5)
    assert result.bags[0].written == 5 and not result.bags[0].failed
    rows = manifest(root)
    kept = [i for i in range(6) if i != 2]
    assert [r["sequence"] for r in rows] == ["run"] * 5
    assert [r["timestamp"] for r in rows] == [stamp_text(rec.rgb_stamps[i]) for i in kept]  # exact to the ns
    assert [Path(r["rgb"]).stem for r in rows] == [f"run_{i:06d}" for i in kept]  # colour message index
    for row, i in zip(rows, kept):
        if colour == "jpeg":  # copied as recorded: the very bytes
            assert (root / row["rgb"]).read_bytes() == rec.rgb_payloads[i]
        else:  # lossless: every pixel
            assert np.array_equal(read_colour(root / row["rgb"]), rec.rgb[i])
        mm = cv2.imread(str(root / row["depth"]), cv2.IMREAD_UNCHANGED)
        assert mm.dtype == np.uint16 and np.array_equal(mm, rec.depth_mm[i])
        valid = rec.depth_m[i] > 0
        assert np.array_equal(mm > 0, valid)
        error = np.abs(mm[valid] / 1000.0 - rec.depth_m[i][valid])
        # within 1 mm of what was recorded; 32FC1 compressedDepth is quantised inverse depth (half a step,
        # d² / depthQuantA / 2 ≈ 3.2 mm at 8 m, plus the millimetre rounding)
        assert error.max() <= (0.004 if depth == "compressedDepth32" else 0.0005 + 1e-6)
    camera = json.loads((root / "camera.json").read_text())
    assert camera["K"] == list(K) and (camera["width"], camera["height"]) == SIZE
    loaded = load_camera(root / "camera.json")
    assert (loaded.camera.fx, loaded.camera.fy, loaded.camera.cx, loaded.camera.cy) == (K[0], K[4], K[2], K[5])


@needs_ros
def test_imported_set_loads_through_the_stage1_datamodule_and_gaft_prior(tmp_path):
    from gaft.data.forent_datamodule import ForEntDataModule
    from gaft.priors import Proximity

    record(tmp_path / "a.bag", False, frames=4, ground=True)  # depth of flat ground: RANSAC finds its plane
    record(tmp_path / "b", True, "jpeg", "compressedDepth", frames=4, seed=1, ground=True)
    root = tmp_path / "set"
    import_bags([tmp_path / "a.bag", tmp_path / "b"], root, config())
    dm = ForEntDataModule(str(root), Proximity(), batch_size=2, val_frac=0.5, split_seed=0)
    dm.setup()
    assert len(dm.train_set) + len(dm.val_set) == 8 and len(dm.val_set) == 4  # one bag = one sequence
    batch = next(iter(dm.train_dataloader()))
    assert batch["image"].shape == (2, 3, 224, 224)
    assert main(["prior", "--data", str(root), "--out", str(tmp_path / "prior")]) == 0
    summary = json.loads((tmp_path / "prior" / "summary.json").read_text())
    assert summary["frames"] == 8 and summary["unreadable"] == 0 and summary["ok"] == 8


@needs_ros
def test_resume_skip_and_changed_settings(tmp_path):
    record(tmp_path / "run.bag", False, frames=6)
    root = tmp_path / "set"
    import_bags([tmp_path / "run.bag"], root, config())
    again = import_bags([tmp_path / "run.bag"], root, config())
    assert again.bags[0].status == "already imported" and again.written == 0 and again.frames == 6
    # an interrupted import: two frames missing, the record still 'running'
    for name in ("run_000001", "run_000004"):
        (root / "depth" / "run" / f"{name}.png").unlink()
    record_file = root / "import" / "run.json"
    data = json.loads(record_file.read_text())
    record_file.write_text(json.dumps({**data, "status": "running"}))
    resumed = import_bags([tmp_path / "run.bag"], root, config())
    assert (resumed.bags[0].written, resumed.bags[0].existing, resumed.frames) == (2, 4, 6)
    with pytest.raises(BagError, match=r"imported with other settings \(every 1 → 2\).*--overwrite true"):
        import_bags([tmp_path / "run.bag"], root, config(every=2))
    redone = import_bags([tmp_path / "run.bag"], root, config(every=2, overwrite=True))
    assert redone.frames == 3 and redone.bags[0].counts["subsampled_out"] == 3
    assert sorted(p.stem for p in (root / "rgb" / "run").iterdir()) == ["run_000000", "run_000002", "run_000004"]
    # a second bag joins the set in its own run; the manifest lists both
    record(tmp_path / "other", True, frames=3, seed=2)
    both = import_bags([tmp_path / "other"], root, config(every=2))
    assert both.frames == 3 + 2 and both.sequences == 2
    assert {r["sequence"] for r in manifest(root)} == {"run", "other"}


@needs_ros
def test_two_workers_write_the_same_files(tmp_path):
    record(tmp_path / "run", True, "bgr8", "32FC1", frames=8)
    one = import_bags([tmp_path / "run"], tmp_path / "one", config())
    two = import_bags([tmp_path / "run"], tmp_path / "two", config(workers=2))
    assert one.written == two.written == 8
    for path in sorted((tmp_path / "one").rglob("*.png")):
        assert path.read_bytes() == (tmp_path / "two" / path.relative_to(tmp_path / "one")).read_bytes()
    assert (tmp_path / "one" / "manifest.csv").read_text() == (tmp_path / "two" / "manifest.csv").read_text()


@needs_ros
def test_max_hz_and_stamp_choice(tmp_path):
    record(tmp_path / "run.bag", False, frames=10, period_ms=100.0, jitter_ms=3.0)
    result = import_bags([tmp_path / "run.bag"], tmp_path / "a", config(max_hz=5.0))
    assert [Path(r["rgb"]).stem for r in manifest(tmp_path / "a")] == [f"run_{i:06d}" for i in (0, 2, 4, 6, 8)]
    assert result.bags[0].counts["subsampled_out"] == 5
    # receive times lag by 20-40 ms, independently per message: pairing needs a wider tolerance
    result = import_bags([tmp_path / "run.bag"], tmp_path / "b", config(stamp="bag", sync_tolerance=0.06))
    assert result.frames == 10


@needs_ros
def test_distortion_is_refused_undistorted_or_ignored(tmp_path):
    d = (-0.2, 0.05, 0.001, -0.002, 0.0)
    rec = record(tmp_path / "run.bag", False, frames=3, info={"d": d})
    with pytest.raises(BagError, match=r"non-zero distortion \(plumb_bob, D = \[-0.2, 0.05.*--undistort true.*"
                                        r"--ignore_distortion true"):
        import_bags([tmp_path / "run.bag"], tmp_path / "a", config())
    result = import_bags([tmp_path / "run.bag"], tmp_path / "b", config(undistort=True))
    Kmat = np.array(K).reshape(3, 3)
    new, _ = cv2.getOptimalNewCameraMatrix(Kmat, np.array(d), SIZE, 0.0, SIZE)
    camera = json.loads((tmp_path / "b" / "camera.json").read_text())
    assert np.allclose(np.array(camera["K"]).reshape(3, 3), new) and camera["K"][1] == 0.0
    assert "undistorted" in result.bags[0].notes[0]
    expected = cv2.undistort(rec.rgb[0], Kmat, np.array(d), None, new)  # OpenCV's own one-call path
    got = read_colour(tmp_path / "b" / "rgb" / "run" / "run_000000.png")
    diff = np.abs(got.astype(int) - expected.astype(int))
    assert diff.mean() < 1.0 and np.percentile(diff, 99) <= 4  # the same maps up to OpenCV's fixed-point weights
    assert np.abs(got.astype(int) - rec.rgb[0].astype(int)).mean() > 20  # the images did move
    ignored = import_bags([tmp_path / "run.bag"], tmp_path / "c", config(ignore_distortion=True))
    assert json.loads((tmp_path / "c" / "camera.json").read_text())["K"] == list(K)
    assert "distortion ignored" in ignored.bags[0].notes[0]


def _camera_change(tmp_path: Path) -> list:
    ts = typestore(False)
    from bag_fixtures import T0

    later = T0 + 350 * MS
    return [("/camera/color/camera_info", later, camera_info(ts, later, k=(60.0, 0, 32, 0, 60.0, 24, 0, 0, 1)))]


BAD = {
    "camera_info size": (dict(info={"size": (80, 60)}), {},
                         r"camera_info says 80x60 but the images on /camera/color/image_raw are 64x48"),
    "camera change": ("change", {}, r"message \d+ \(t = 1700000000\.\d{9} s\): the camera changes mid-bag \(K "),
    "colour encoding": (dict(colour="bayer_rggb8"), {},
                        r"topic /camera/color/image_raw, message 0 \(t = .*\): encoding 'bayer_rggb8' is not "
                        r"supported for colour \(supported: rgb8, bgr8, rgba8, bgra8, mono8"),
    "8-bit depth": (dict(depth="mono8"), {}, r"encoding 'mono8' is not supported for depth \(8-bit images are "
                                              r"visualisations, not depth\)"),
    "depth not registered": (dict(depth_size=(32, 24)), {},
                             r"depth images are 32x24 but the colour images .* are 64x48; gaft needs depth registered "
                             r"to the colour camera"),
    "zero stamps": (dict(zero_stamps=True), {}, r"every header stamp is 0 .* pass --stamp bag"),
    "missing topic": ({}, dict(depth_topic="/camera/depth/nope"),
                      r"no topic '/camera/depth/nope' \(given by --depth_topic\); its topics are: "
                      r"/camera/color/camera_info \(sensor_msgs/msg/CameraInfo, 6\)"),
    "wrong type": ({}, dict(rgb_topic="/status"), r"topic /status: carries std_msgs/msg/String, expected "
                                                  r"sensor_msgs/msg/Image or sensor_msgs/msg/CompressedImage"),
    "no pairs": ({}, dict(sync_tolerance=0.0), r"no colour image on .* has a depth image .* within --sync_tolerance"),
}


@needs_ros
@pytest.mark.parametrize("case", list(BAD))
def test_each_bad_bag_gives_its_clear_error(tmp_path, case):
    fixture, options, message = BAD[case]
    ts = typestore(False)
    status = ts.types["std_msgs/msg/String"](data="ok")
    extra = [("/status", 1_700_000_000 * NS, status)]
    if fixture == "change":
        extra += _camera_change(tmp_path)
        fixture = {}
    record(tmp_path / "run.bag", False, extra=extra, **fixture)
    with pytest.raises(BagError, match=message) as err:
        import_bags([tmp_path / "run.bag"], tmp_path / "set", config(**options))
    assert str(tmp_path / "run.bag") in str(err.value)  # every message names the bag
    assert not (tmp_path / "set" / "manifest.csv").exists() or not manifest(tmp_path / "set")


@needs_ros
def test_bad_paths_and_names(tmp_path):
    (tmp_path / "lonely.db3").write_bytes(b"")
    with pytest.raises(BagError, match="without metadata.yaml beside it"):
        import_bags([tmp_path / "lonely.db3"], tmp_path / "set", config())
    with pytest.raises(BagError, match="does not exist"):
        import_bags([tmp_path / "nope.bag"], tmp_path / "set", config())
    record(tmp_path / "run.bag", False, frames=2)
    (tmp_path / "x").mkdir()
    record(tmp_path / "x" / "run.bag", False, frames=2)
    with pytest.raises(BagError, match="have the same name 'run'"):
        import_bags([tmp_path / "run.bag", tmp_path / "x" / "run.bag"], tmp_path / "set", config())
    with pytest.raises(BagError, match="--undistort and --ignore_distortion exclude each other"):
        import_bags([tmp_path / "run.bag"], tmp_path / "set", config(undistort=True, ignore_distortion=True))


@needs_ros
def test_an_undecodable_frame_is_counted_not_fatal(tmp_path, capsys):
    record(tmp_path / "run", True, "png", frames=5, corrupt=(3,))
    code = main(["data", "import-bag", str(tmp_path / "run"), "--out", str(tmp_path / "set"), *TOPICS,
                 "--progress", "false"])
    assert code == 0
    out, err = capsys.readouterr()
    assert "run: 5 frames (4 written, 0 already there, 1 failed)" in out
    assert "frames that could not be decoded: 1" in err and "message 3" in err
    assert len(manifest(tmp_path / "set")) == 4


@needs_ros
def test_import_command_options_and_user_errors(tmp_path, capsys):
    record(tmp_path / "run.bag", False, frames=3)
    base = ["data", "import-bag", str(tmp_path / "run.bag"), "--out", str(tmp_path / "set"), *TOPICS,
            "--progress", "false"]
    assert main([*base, "--every", "2", "--jpeg_quality", "90"]) == 0
    out = capsys.readouterr().out
    assert "run: 2 frames (2 written" in out and "1 left out by --every/--max_hz" in out
    assert "manifest.csv: 2 frames in 1 sequence(s) (camera.json)" in out
    assert main(base) == 1  # other settings than the set holds
    err = capsys.readouterr().err
    assert err.startswith("gaft data import-bag: ") and "every 2 → 1" in err and "Traceback" not in err
    config_file = tmp_path / "bag.yaml"
    config_file.write_text("sync_tolerance: 0.03\nevery: 2\njpeg_quality: 90\n")
    with pytest.raises(SystemExit):
        main([*base, "--config", str(config_file), "--print_config"])
    printed = capsys.readouterr().out
    assert "sync_tolerance: 0.03" in printed and "rgb_topic: /camera/color/image_raw" in printed


# hazard sets ---------------------------------------------------------------------------------------------


def _stamps(rec) -> np.ndarray:
    return np.array(rec.rgb_stamps, dtype=np.int64)


@needs_ros
def test_hazard_set_windows_normals_and_validation(tmp_path):
    a = record(tmp_path / "a.bag", False, frames=100, period_ms=200.0, seed=3)  # 20 s at 5 Hz
    b = record(tmp_path / "b", True, "jpeg", frames=100, period_ms=200.0, seed=4)
    t0 = a.rgb_stamps[0]
    events = {("a", t0 + 10 * NS): "log", ("b", t0 + 6 * NS): "protrusion", ("b", t0 + 15 * NS): "log"}
    text = "bag,time,scenario,note\n" + "".join(f"{bag},{stamp_text(t)},{s},checked\n" for (bag, t), s in
                                                 events.items())
    events_file = _events(tmp_path, text)
    cfg = HazardSetConfig(COLOUR_TOPIC, window=2.0, margin=0.4, gap=3.0, normal_every=1.0)
    result = build_hazard_set([tmp_path / "a.bag", tmp_path / "b"], events_file, tmp_path / "hz", cfg)
    rows = manifest(tmp_path / "hz")
    HazardManifest.load(tmp_path / "hz", decode=True)  # the manifest validates
    stamps = {"a": _stamps(a), "b": _stamps(b)}
    positives = [r for r in rows if r["label"] == "1"]
    for (bag, t), scenario in events.items():
        inside = [i for i, s in enumerate(stamps[bag]) if t - 2 * NS <= s <= t - 400 * MS]
        mine = [r for r in positives if r["frame_id"].startswith(bag + "_") and
                t - 2 * NS <= parse_seconds(r["timestamp"]) <= t]
        assert [r["frame_id"] for r in mine] == [f"{bag}_{i:06d}" for i in inside]  # exact membership
        assert {r["scenario"] for r in mine} == {scenario} and len({r["sequence"] for r in mine}) == 1
    assert len(positives) == sum(e["frames"] for e in result.events)
    assert len({r["sequence"] for r in positives}) == 3  # one sequence per event
    for r in rows:
        if r["label"] == "0":
            bag = r["frame_id"].split("_")[0]
            times = [t for (b_, t) in events if b_ == bag]
            assert min(abs(parse_seconds(r["timestamp"]) - t) for t in times) >= 3 * NS  # never within the gap
            assert r["scenario"] == "" and r["sequence"].startswith(f"{bag}_normal_")
    normals_a = sorted(parse_seconds(r["timestamp"]) for r in rows if r["label"] == "0" and r["frame_id"][0] == "a")
    assert all(np.diff(normals_a)[np.diff(normals_a) < 3 * NS] >= 800 * MS)  # one per --normal_every in a stretch
    first = next(r for r in positives if r["frame_id"].startswith("a_"))
    i = int(first["frame_id"].split("_")[1])
    assert np.array_equal(read_colour(tmp_path / "hz" / first["path"]), a.rgb[i])
    first_b = next(r for r in positives if r["frame_id"].startswith("b_"))
    assert (tmp_path / "hz" / first_b["path"]).read_bytes() == b.rgb_payloads[int(first_b["frame_id"].split("_")[1])]
    again = build_hazard_set([tmp_path / "a.bag", tmp_path / "b"], events_file, tmp_path / "hz", cfg)
    assert again.written == 0 and again.existing == len(rows)


@needs_ros
def test_hazard_set_errors_name_the_events_line(tmp_path, capsys):
    rec = record(tmp_path / "a.bag", False, frames=50, period_ms=200.0)
    t0 = rec.rgb_stamps[0]
    cfg = HazardSetConfig(COLOUR_TOPIC, window=2.0, margin=0.4, gap=3.0)
    far = _events(tmp_path, f"bag,time,scenario\na,{stamp_text(t0 + 5 * NS)},log\n"
                            f"a,{stamp_text(t0 + 500 * NS)},protrusion\n")
    with pytest.raises(EventsError, match=r"events.csv:3: no image of /camera/color/image_raw in bag a between"):
        build_hazard_set([tmp_path / "a.bag"], far, tmp_path / "hz", cfg)
    assert not (tmp_path / "hz" / "images").exists()  # checked before any image is written
    code = main(["data", "hazard-set", "--bags", str(tmp_path / "a.bag"), "--events",
                 str(_events(tmp_path, "bag,time,scenario\nzz,1,log\na,2,protrusion\n")), "--out",
                 str(tmp_path / "hz"), "--rgb_topic", COLOUR_TOPIC, "--progress", "false"])
    err = capsys.readouterr().err
    assert code == 1 and err.startswith("gaft data hazard-set: ") and "events.csv:2: bag 'zz' is not among" in err
    with pytest.raises(BagError, match="--gap must be at least --window"):
        build_hazard_set([tmp_path / "a.bag"], far, tmp_path / "hz", HazardSetConfig(COLOUR_TOPIC, gap=1.0))


@needs_ros
def test_propose_candidates_then_verify(tmp_path, capsys):
    ts = typestore(True)
    from bag_fixtures import T0

    Joy, Header, Time = ts.types["sensor_msgs/msg/Joy"], ts.types["std_msgs/msg/Header"], \
        ts.types["builtin_interfaces/msg/Time"]
    String = ts.types["std_msgs/msg/String"]
    extra = []
    for k in range(200):  # 20 Hz for 10 s; a person drives at 2.0-2.5 s and 7.0-7.4 s
        t = T0 + k * 50 * MS
        active = 40 <= k < 50 or 140 <= k < 148
        axes = np.array([0.6 if active else 0.01, 0.0], np.float32)
        extra.append(("/joy", t + 5 * MS, Joy(header=Header(stamp=Time(sec=t // NS, nanosec=t % NS), frame_id=""),
                                             axes=axes, buttons=np.zeros(4, np.int32))))
        if k % 10 == 0:
            extra.append(("/mode", t, String(data="manual" if 40 <= k < 60 or k >= 150 else "auto")))
    record(tmp_path / "run", True, frames=4, extra=extra)
    joy = propose_events([tmp_path / "run"], ProposeConfig("/joy", propose_quiet=2.0))
    assert [(c.bag, c.time_ns) for c in joy] == [("run", T0 + 40 * 50 * MS), ("run", T0 + 140 * 50 * MS)]
    mode = propose_events([tmp_path / "run"], ProposeConfig("/mode", propose_value="manual"))
    assert [c.time_ns for c in mode] == [T0 + 40 * 50 * MS, T0 + 150 * 50 * MS] and "auto -> manual" in mode[0].note
    events_file = tmp_path / "candidates.csv"
    base = ["data", "hazard-set", "--bags", str(tmp_path / "run"), "--events", str(events_file),
            "--rgb_topic", COLOUR_TOPIC, "--progress", "false"]
    assert main([*base, "--propose_from", "/joy", "--propose_quiet", "2"]) == 0
    assert "2 candidate event(s) from /joy (run: 2)" in capsys.readouterr().out
    lines = events_file.read_text().splitlines()
    assert lines[0] == "bag,time,scenario,note" and lines[1].startswith(f"run,{stamp_text(T0 + 2 * NS)},,")
    assert main([*base, "--propose_from", "/joy"]) == 1  # never overwrites a file that may hold verified events
    capsys.readouterr()
    assert main([*base, "--out", str(tmp_path / "hz")]) == 1  # unverified: the scenario is empty
    assert "empty scenario: a proposed event must be verified" in capsys.readouterr().err
    with pytest.raises(BagError, match=r"topic /camera/color/camera_info: carries sensor_msgs/msg/CameraInfo, "
                                        r"expected sensor_msgs/msg/Joy or"):
        propose_events([tmp_path / "run"], ProposeConfig("/camera/color/camera_info"))


@needs_ros
def test_messages_are_written_in_receive_order(tmp_path):
    # the fixture's own promise, which every import test relies on
    ts = typestore(True)
    messages = [("/camera/color/camera_info", t, camera_info(ts, t)) for t in (3 * NS, 1 * NS, 2 * NS)]
    write_messages(tmp_path / "order", True, messages)
    from gaft.data.bags.reader import open_bag, resolve_bag, walk

    source = resolve_bag(tmp_path / "order" / "order.db3")  # a storage file stands for its folder
    with open_bag(source) as reader:
        assert [m.bag_ns for m in walk(reader, source, reader.topics["/camera/color/camera_info"].connections)] == \
            [NS, 2 * NS, 3 * NS]
