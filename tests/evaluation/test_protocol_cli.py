import json

from gaft.cli import main
from gaft.evaluation.features import save_features, synthetic_feature_table


def test_gaft_loso_runs_prints_and_logs(tmp_path, capsys):
    table = synthetic_feature_table({"log": 8, "protrusion": 7}, normals=80, variants=2, dim=8, signal="shared")
    table.meta.update({"method": "frozen_rollout", "pooling": "rollout"})
    features = save_features(tmp_path / "features.npz", table)
    out = tmp_path / "loso"
    args = ["loso", "--features", str(features), "--out", str(out), "--protocol.repetitions", "2",
            "--protocol.chunk", "2", "--protocol.probe.steps", "30", "--protocol.progress", "false", "--run", "1"]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "frozen_rollout, run 1: 2 repetitions × 2 directions" in printed
    assert "always hazard F2" in printed and "stratified random F2" in printed
    summary = json.loads((out / "summary.json").read_text())
    assert summary["run"] == 1 and summary["repetitions_done"] == 2
    assert list((out / "tensorboard").glob("events.out.tfevents.*"))
    # other settings in the same directory: refused with the key named
    assert main([*args[:-2], "--run", "2"]) == 2
    assert "run: recorded 1, requested 2" in capsys.readouterr().err


def test_gaft_loso_reports_a_bad_feature_file(tmp_path, capsys):
    (tmp_path / "f.npz").write_bytes(b"nope")
    assert main(["loso", "--features", str(tmp_path / "f.npz"), "--out", str(tmp_path / "o"),
                 "--protocol.progress", "false"]) == 2
    assert "not a readable .npz" in capsys.readouterr().err
