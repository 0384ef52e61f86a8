"""``gaft test`` end to end: tiny backbone, a small hazard set, 2 repetitions."""

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from hazard_fixtures import make_hazard_set

from gaft.backbone import BackboneConfig, VisionTransformer
from gaft.cli import lightning_cli, main
from gaft.evaluation.features import load_features
from gaft.evaluation.protocol import RESULT_COLUMNS
from gaft.evaluation.splits import LosoSplitter
from gaft.modules.extractor import HazardFeatureExtractor
from gaft.pipelines.hazard import Stage2Runner

CONFIGS = Path(__file__).resolve().parents[2] / "configs" / "probe"
SIZE = 42


@pytest.fixture(scope="module")
def hazard_root(tmp_path_factory):
    return make_hazard_set(tmp_path_factory.mktemp("hz"))  # 6 log + 6 protrusion positives, 18 normals


pytestmark = [pytest.mark.filterwarnings("ignore::gaft.backbone.RandomInitWarning"),
              pytest.mark.usefixtures("one_thread", "plain_argv")]


def _args(config: str, root: Path, out: Path, cache: Path, *extra: str) -> list[str]:
    return [
        "test", "--config", str(CONFIGS / config),
        "--data.root", str(root), "--data.size", str(SIZE), "--data.num_workers", "0",
        "--model.backbone.name", "tiny", "--model.backbone.img_size", str(SIZE),
        "--model.protocol.repetitions", "2", "--model.protocol.chunk", "2", "--model.protocol.probe.steps", "100",
        "--model.protocol.tensorboard", "false", "--model.protocol.progress", "false",
        "--model.out_dir", str(out), "--model.cache_dir", str(cache),
        "--trainer.default_root_dir", str(out), "--trainer.enable_progress_bar", "false",
        "--trainer.accelerator", "cpu",
        *extra,
    ]


class ForwardCounter:
    def __init__(self, monkeypatch):
        self.images = 0
        original = VisionTransformer.forward

        def counted(module, x, return_attention=False):
            self.images += int(x.shape[0])
            return original(module, x, return_attention)

        monkeypatch.setattr(VisionTransformer, "forward", counted)


@pytest.fixture(scope="module")
def first_run(hazard_root, tmp_path_factory):
    base = tmp_path_factory.mktemp("run")
    out, cache = base / "frozen", base / "cache"
    assert main(_args("demo_frozen.yaml", hazard_root, out, cache)) == 0
    return out, cache


def _results(out: Path) -> list[dict]:
    with (out / "results.csv").open() as handle:
        return list(csv.DictReader(handle))


def test_gaft_test_writes_the_protocol_outputs(first_run):
    out, cache = first_run
    rows = _results(out)
    assert tuple(rows[0]) == RESULT_COLUMNS
    assert [(r["repetition"], r["heldout_scenario"]) for r in rows] == [
        ("0", "log"), ("0", "protrusion"), ("1", "log"), ("1", "protrusion")
    ]
    # a test set holds the 6 original positives of its scenario and half of the 18 normals: no variant
    assert all(int(r["tp"]) + int(r["fn"]) == 6 and int(r["fp"]) + int(r["tn"]) == 9 for r in rows)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["method"] == "demo_frozen" and summary["run"] is None and summary["adapter_params"] == 0
    assert summary["pooling"] == "rollout" and summary["repetitions_done"] == 2
    assert summary["feature_cache"]["hit"] is False and summary["feature_cache"]["images_forwarded"] == 30 + 12 * 20
    assert summary["counts"] == {"positives": {"log": 6, "protrusion": 6}, "normals": 18, "variants": 240}
    assert (out / "config.yaml").is_file()
    assert len(list(cache.glob("*.npz"))) == 3 and len(list(cache.glob("*.json"))) == 3


def test_feature_file_has_20_variants_per_positive_and_none_in_test_sets(first_run):
    out, _ = first_run
    table = load_features(out / "features_rollout.npz")
    assert table.meta["method"] == "demo_frozen" and table.meta["pooling"] == "rollout"
    orig, aug = ~table.is_augmented, table.is_augmented
    assert orig.sum() == 30 and aug.sum() == 12 * 20
    sources, counts = np.unique(table.source[aug], return_counts=True)
    positives = table.frame_id[orig & (table.label == 1)]
    assert sorted(sources.tolist()) == sorted(positives.tolist()) and (counts == 20).all()
    assert (table.label[aug] == 1).all() and (table.source[orig] == table.frame_id[orig]).all()
    assert table.frame_id[aug][0] == f"{table.source[aug][0]}#aug00"
    splitter = LosoSplitter(table, seed=0, folds=5)
    for rep in range(2):
        for split in splitter.splits(rep):
            assert not table.is_augmented[split.test].any()
            assert table.is_augmented[split.train].sum() == 6 * 20  # the other scenario's variants


def test_second_run_reads_the_cache_without_a_backbone_forward(first_run, hazard_root, tmp_path, monkeypatch):
    out, cache = first_run
    counter = ForwardCounter(monkeypatch)
    again = tmp_path / "again"
    cli = lightning_cli(_args("demo_frozen.yaml", hazard_root, again, cache))
    assert counter.images == 0 and cli.model.images_forwarded == 0
    summary = json.loads((again / "summary.json").read_text())
    assert summary["feature_cache"] == {**summary["feature_cache"], "hit": True, "images_forwarded": 0}
    assert _results(again) == _results(out)
    np.testing.assert_array_equal(
        load_features(again / "features_mean.npz").features, load_features(out / "features_mean.npz").features
    )
    # a pooling control is another primary pooling on the same cache entries
    control = tmp_path / "mean"
    lightning_cli(_args("demo_frozen.yaml", hazard_root, control, cache, "--model.pooling", "[mean, rollout, cls]",
                        "--model.method", "frozen_mean"))
    assert counter.images == 0
    summary = json.loads((control / "summary.json").read_text())
    assert summary["pooling"] == "mean" and summary["method"] == "frozen_mean"


def _adapter_file(path: Path, backbone: BackboneConfig) -> tuple[Path, int]:
    io = pytest.importorskip("gaft.adapters.io", reason="Stage 1's adapter files (gaft.adapters.io) are not there")
    from gaft.adapters import ADAPTERS

    adapter = ADAPTERS.build({"name": "lora_qkv", "init_args": {"r": 4}}).inject(backbone.build())
    with torch.no_grad(), torch.random.fork_rng():
        torch.manual_seed(1)
        for name, param in adapter.named_parameters():
            if name.endswith("lora_B"):
                param.normal_(0.0, 0.5)  # B starts at zero; a trained adapter has moved it
    return io.save_adapter(path, adapter, backbone), adapter.num_parameters()


def test_adapter_file_changes_features_and_is_recorded(first_run, hazard_root, tmp_path):
    out, cache = first_run
    file, params = _adapter_file(tmp_path / "adapter.safetensors", BackboneConfig(name="tiny", img_size=SIZE))
    assert params > 0
    template = str(tmp_path / "gaft" / "{method}" / "run{run}")
    cli = lightning_cli(_args("gaft.yaml", hazard_root, Path(template), cache, "--model.adapter", str(file),
                              "--model.run", "3", "--data.variants", "2", "--model.method", "gaft_qkv"))
    run_dir = tmp_path / "gaft" / "gaft_qkv" / "run3"
    assert Stage2Runner(cli.model, cli.trainer).out_dir == run_dir and cli.model.images_forwarded == 30 + 12 * 2
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["method"] == "gaft_qkv" and summary["run"] == 3 and summary["adapter_params"] == params
    assert summary["adapter_file"] == str(file)
    adapted = load_features(run_dir / "features_rollout.npz")
    frozen = load_features(out / "features_rollout.npz")
    assert adapted.meta["adapter_params"] == params and adapted.meta["method"] == "gaft_qkv"
    orig = ~frozen.is_augmented  # originals come first in both files
    assert adapted.frame_id[:30].tolist() == frozen.frame_id[orig].tolist()
    assert np.abs(adapted.features[:30] - frozen.features[orig]).max() > 1e-3
    assert len(list(cache.glob("*.npz"))) == 6  # its own entries beside the frozen ones


def test_adapter_trained_on_another_backbone_is_refused(tmp_path):
    file, _ = _adapter_file(tmp_path / "adapter.safetensors", BackboneConfig(name="tiny", img_size=SIZE, seed=5))
    from gaft.adapters.io import AdapterMismatchError

    with pytest.raises(AdapterMismatchError, match="weights_sha256"):
        HazardFeatureExtractor(backbone=BackboneConfig(name="tiny", img_size=SIZE), adapter=str(file))


def test_a_rerun_into_another_methods_folder_is_refused_before_anything_is_replaced(first_run, hazard_root, capsys):
    out, cache = first_run
    before = {p.name: p.stat().st_mtime_ns for p in out.iterdir() if p.is_file()}
    assert main(_args("demo_frozen.yaml", hazard_root, out, cache, "--model.method", "frozen_other")) == 2
    err = capsys.readouterr().err
    assert "holds the evaluation of another method" in err and "method: recorded 'demo_frozen'" in err
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir() if p.is_file()} == before
