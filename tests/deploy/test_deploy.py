"""Deployment: the deployable probe (`gaft probe fit`), the detector bundle (`gaft export`), `HazardDetector`, ONNX."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hazard_fixtures import make_hazard_set

from gaft.adapters import ADAPTERS
from gaft.adapters.io import backbone_record, load_adapter, save_adapter
from gaft.backbone import BackboneConfig
from gaft.cli import main
from gaft.data.hazard import HazardManifest
from gaft.data.preprocess import normalize_rgb, preprocess
from gaft.deploy import (
    BundleError,
    DetectorModule,
    DetectorNetwork,
    HazardDetector,
    read_bundle,
)
from gaft.deploy.bundle import build_network
from gaft.deploy.provenance import adapter_provenance, now
from gaft.evaluation.deploy_probe import DeployableProbe, fit_deployable_probe, load_probe, save_probe
from gaft.evaluation.features import load_features, synthetic_feature_table
from gaft.evaluation.metrics import best_threshold
from gaft.evaluation.protocol import ProtocolConfig, evaluate_chunk
from gaft.evaluation.splits import LosoSplitter
from gaft.heads.probe import ProbeConfig

CONFIGS = Path(__file__).resolve().parents[2] / "configs" / "probe"
SIZE = 42
BACKBONE = BackboneConfig(name="tiny", img_size=SIZE)

pytestmark = [pytest.mark.filterwarnings("ignore::gaft.backbone.RandomInitWarning"),
              pytest.mark.usefixtures("one_thread", "plain_argv")]


def _adapter_file(path: Path, name: str, init_args: dict, backbone: BackboneConfig = BACKBONE) -> Path:
    """A saved adapter with random, non-zero parameters (a fresh LoRA's B is zero: the frozen model)."""
    adapter = ADAPTERS.build({"name": name, "init_args": init_args}).inject(backbone.build())
    with torch.no_grad(), torch.random.fork_rng():
        torch.manual_seed(1)
        for _, param in adapter.named_parameters():
            param.normal_(0.0, 0.5)
    return save_adapter(path, adapter, backbone)


def _fit_args(hazard: Path, out: Path, cache: Path, adapter: Path | None, *extra: str) -> list[str]:
    config = "gaft.yaml" if adapter else "demo_frozen.yaml"
    return [
        "probe", "fit", "--config", str(CONFIGS / config), "--data.root", str(hazard), "--data.size", str(SIZE),
        "--data.num_workers", "0", "--data.variants", "2", "--model.backbone.name", "tiny",
        "--model.backbone.img_size", str(SIZE), "--model.method", "gaft_qkv", "--model.cache_dir", str(cache),
        "--model.protocol.probe.steps", "100", "--trainer.accelerator", "cpu",
        "--trainer.enable_progress_bar", "false", "--trainer.enable_model_summary", "false", "--out", str(out),
        *(["--model.adapter", str(adapter), "--model.run", "0"] if adapter else []), *extra,
    ]


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """A hazard set (6 log, 6 protrusion, 18 normals at 48×64), a LoRA adapter, its probe and its bundles."""
    base = tmp_path_factory.mktemp("deploy")
    hazard = make_hazard_set(base / "hazard")
    adapter = _adapter_file(base / "lora.safetensors", "lora_qkv", {"r": 4})
    assert main(_fit_args(hazard, base / "probe", base / "cache", adapter)) == 0
    assert main(["export", "--backbone.name", "tiny", "--backbone.img_size", str(SIZE), "--adapter", str(adapter),
                 "--probe", str(base / "probe"), "--out", str(base / "detector")]) == 0
    manifest = HazardManifest.load(hazard)
    frames = [manifest.read_rgb(i) for i in range(len(manifest))]
    return {"base": base, "hazard": hazard, "adapter": adapter, "probe": base / "probe",
            "bundle": base / "detector", "frames": frames}


# the deployable probe ---------------------------------------------------------------------------


@pytest.mark.filterwarnings("ignore::gaft.evaluation.deploy_probe.ThresholdScaleWarning")
def test_loso_threshold_pools_out_of_scenario_scores_of_every_original_once():
    table = synthetic_feature_table({"log": 8, "protrusion": 7}, normals=40, variants=3, dim=16, signal="shared",
                                    seed=3)
    cfg = ProtocolConfig(folds=3, probe=ProbeConfig(steps=60))
    fitted = fit_deployable_probe(table, cfg, "loso")
    originals = np.flatnonzero(~table.is_augmented)
    assert sorted(fitted.held_out["rows"].tolist()) == originals.tolist()  # each original scored exactly once
    # the held-out scores are the protocol's repetition-0 test scores: a probe that never saw the scenario
    # (nor that normal part) scores it
    splits = LosoSplitter(table, seed=cfg.seed, folds=cfg.folds).splits(0)
    protocol = evaluate_chunk(table, splits, cfg.folds, cfg.beta, cfg.probe)
    by_row = dict(zip(fitted.held_out["rows"].tolist(), fitted.held_out["scores"]))
    for sp in splits:
        _, scores = protocol.test_scores[(0, sp.direction)]
        np.testing.assert_allclose([by_row[r] for r in sp.test], scores, atol=1e-5)
    threshold, f2 = best_threshold(fitted.held_out["scores"], table.label[fitted.held_out["rows"]])
    assert fitted.threshold == threshold and fitted.estimate["f2"] == pytest.approx(f2)
    assert [p["held_out"] for p in fitted.estimate["per_held_out"]] == ["log", "protrusion"]
    assert [p["positives"] for p in fitted.estimate["per_held_out"]] == [8, 7]
    assert sum(p["normals"] for p in fitted.estimate["per_held_out"]) == 40


def test_cv_threshold_scores_folds_of_whole_source_frames_and_the_probe_sees_every_row():
    table = synthetic_feature_table({"log": 8, "protrusion": 7}, normals=40, variants=3, dim=16, signal="shared",
                                    seed=3)
    cfg = ProtocolConfig(folds=5, probe=ProbeConfig(steps=60))
    fitted = fit_deployable_probe(table, cfg, "cv")
    assert sorted(fitted.held_out["rows"].tolist()) == np.flatnonzero(~table.is_augmented).tolist()
    assert fitted.estimate["threshold_by"] == "cv" and len(fitted.estimate["per_held_out"]) == 5
    # the final probe trained on every row: its standardisation is the mean of all rows, variants included
    np.testing.assert_allclose(fitted.probe.mean.numpy(), table.features.mean(0), atol=1e-5)
    # the folded form scores like the standardised one
    standardised = fitted.probe.scores(table.features).numpy()
    np.testing.assert_allclose(fitted.scores(table.features), standardised, atol=1e-5)
    with pytest.raises(ValueError, match="threshold_by"):
        fit_deployable_probe(table, cfg, "holdout")


def test_probe_files_hold_the_folded_probe_threshold_and_provenance(setup):
    probe = load_probe(setup["probe"])
    record = probe.record
    assert record["format"] == "gaft-probe" and record["pooling"] == "rollout" and record["threshold_by"] == "cv"
    assert record["alarm"] == "logit >= threshold" and record["dim"] == 32
    prov = record["provenance"]
    assert prov["backbone"]["weights_sha256"] == BACKBONE.weights_hash()
    assert prov["adapter"]["sha256"] == adapter_provenance(setup["adapter"])["sha256"]
    assert len(prov["hazard"]["manifest_sha256"]) == 64 and prov["gaft_version"] and prov["date"]
    assert record["estimate"]["scored_originals"] == 30 and record["training"]["rows"] == 30 + 12 * 2
    assert record["preprocess"] == {"size": SIZE, "crop": 448}
    # the stored probe is the deployable probe of the feature file written beside it
    table = load_features(setup["probe"] / "features_rollout.npz")
    cfg = ProtocolConfig(probe=ProbeConfig(**record["training"]["probe"]), **record["training"]["protocol"])
    refit = fit_deployable_probe(table, cfg, "cv")
    np.testing.assert_allclose(probe.weight, refit.weight, atol=1e-6)
    assert probe.threshold == refit.threshold and probe.bias == pytest.approx(refit.bias, abs=1e-6)
    np.testing.assert_allclose(probe.mean, refit.probe.mean.numpy(), atol=1e-6)


def test_probe_fit_loso_reuses_the_cached_features_and_warns_about_scale(setup, monkeypatch, capsys):
    from gaft.backbone import VisionTransformer

    def no_forward(*args, **kwargs):
        raise AssertionError("the backbone ran although every feature is cached")

    monkeypatch.setattr(VisionTransformer, "forward", no_forward)
    out = setup["base"] / "probe_loso"
    assert main(_fit_args(setup["hazard"], out, setup["base"] / "cache", setup["adapter"], "--threshold_by",
                          "loso")) == 0
    captured = capsys.readouterr()
    assert "features from the cache" in captured.out
    assert "warning: threshold_by loso: each loso probe is trained on one scenario" in captured.err
    record = load_probe(out).record
    assert record["threshold_by"] == "loso" and "another scale" in record["threshold_rule"]["warning"]


def test_probe_fit_refuses_an_out_that_is_a_file_before_extracting(setup, tmp_path, monkeypatch, capsys):
    from gaft.backbone import VisionTransformer

    def no_forward(*args, **kwargs):
        raise AssertionError("the features were extracted before --out was checked")

    monkeypatch.setattr(VisionTransformer, "forward", no_forward)
    out = tmp_path / "a_file"
    out.write_text("not a folder")
    assert main(_fit_args(setup["hazard"], out, tmp_path / "cache", setup["adapter"])) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"gaft probe fit: --out {out}: is a file, not a folder"]


# the bundle -------------------------------------------------------------------------------------


def test_bundle_probabilities_equal_the_deployable_probe_on_the_cached_features(setup):
    detector = HazardDetector.load(setup["bundle"])
    probe = load_probe(setup["probe"])
    table = load_features(setup["probe"] / "features_rollout.npz")
    result = detector(setup["frames"])
    logits = probe.scores(table.features[~table.is_augmented])  # originals, in manifest order
    np.testing.assert_allclose(result.probability, 1.0 / (1.0 + np.exp(-logits.astype(np.float64))), atol=1e-5)
    clear = np.abs(logits - probe.threshold) > 1e-4
    np.testing.assert_array_equal(result.alarm[clear], (logits >= probe.threshold)[clear])
    assert detector.threshold == probe.threshold and detector.input_size == SIZE and detector.crop == 448
    # the rule behind the threshold travels into the bundle, for gaft detect to print
    assert detector.threshold_rule == probe.threshold_rule and detector.threshold_rule["rule"] == "cv"
    assert detector.threshold_rule["measured"]["normal_frames"] == 18
    assert result.heatmap.shape == (30, 3, 3) and result.heatmap.min() >= 0.0 and result.heatmap.max() <= 1.0
    assert np.allclose(result.heatmap.reshape(30, -1).max(1), 1.0, atol=1e-6)  # min–max per frame


def test_merged_lora_bundle_equals_the_unmerged_adapter_model(setup):
    detector = HazardDetector.load(setup["bundle"])
    record = detector.record
    assert record["adapter"]["merged"]["name"] == "lora_qkv" and record["adapter"]["kept"] is None
    assert not any("lora" in key for key in read_bundle(setup["bundle"]).tensors)
    adapter = load_adapter(setup["adapter"], BACKBONE)  # LoRA as trained: W x + α·B A x
    assert not adapter.merged
    probe = load_probe(setup["probe"])
    unmerged = DetectorNetwork(adapter.backbone, torch.from_numpy(probe.weight), torch.tensor([probe.bias])).eval()
    images = detector.preprocess(setup["frames"])
    with torch.no_grad():
        logit, heatmap = unmerged(images)
    result = detector.forward_images(images)
    np.testing.assert_allclose(result.probability, torch.sigmoid(logit).numpy(), atol=1e-5)
    np.testing.assert_allclose(result.heatmap, heatmap.numpy(), atol=1e-5)


def _probe_for(directory: Path, backbone: BackboneConfig, adapter: Path | None, dim: int = 32) -> Path:
    """A probe record for ``backbone`` + ``adapter`` with random weights (export needs no fitting)."""
    rng = np.random.default_rng(0)
    probe = DeployableProbe(weight=rng.normal(size=dim).astype(np.float32), bias=0.1, threshold=0.25,
                            threshold_by="cv", estimate={"f2": 0.5})
    record = {"format": "gaft-probe", "version": 1, "pooling": "rollout", "dim": dim, "threshold": 0.25,
              "threshold_by": "cv", "estimate": {"f2": 0.5}, "preprocess": {"size": backbone.img_size, "crop": 448},
              "provenance": {"backbone": backbone_record(backbone), "adapter": adapter_provenance(adapter),
                             "hazard": None, "gaft_version": "test", "date": now()}}
    return save_probe(directory, probe, record)


@pytest.mark.parametrize("name, init_args, kept_key", [("vpt_deep", {"num_prompts": 3}, "prompt_provider.prompts"),
                                                       ("adaptformer", {"bottleneck": 8}, "blocks.0.mlp.down.weight")])
def test_vpt_and_adaptformer_are_kept_as_modules(setup, tmp_path, name, init_args, kept_key):
    adapter = _adapter_file(tmp_path / f"{name}.safetensors", name, init_args)
    probe = _probe_for(tmp_path / "probe", BACKBONE, adapter)
    assert main(["export", "--backbone.name", "tiny", "--backbone.img_size", str(SIZE), "--adapter", str(adapter),
                 "--probe", str(probe), "--out", str(tmp_path / "det")]) == 0
    detector = HazardDetector.load(tmp_path / "det")
    assert detector.record["adapter"]["kept"]["name"] == name and detector.record["adapter"]["merged"] is None
    assert "backbone." + kept_key in read_bundle(tmp_path / "det").tensors
    loaded = load_adapter(adapter, BACKBONE)
    p = load_probe(probe)
    reference = DetectorNetwork(loaded.backbone, torch.from_numpy(p.weight), torch.tensor([p.bias])).eval()
    images = detector.preprocess(setup["frames"][:4])
    with torch.no_grad():
        logit, heatmap = reference(images)
    result = detector.forward_images(images)
    np.testing.assert_allclose(result.logit, logit.numpy(), atol=1e-5)
    np.testing.assert_allclose(result.heatmap, heatmap.numpy(), atol=1e-5)


def test_export_refuses_a_probe_of_another_backbone_or_adapter(setup, tmp_path, capsys):
    common = ["--probe", str(setup["probe"]), "--out", str(tmp_path / "det")]
    other_weights = ["--backbone.name", "tiny", "--backbone.img_size", str(SIZE), "--backbone.seed", "5"]
    assert main(["export", *other_weights, "--adapter", str(setup["adapter"]), *common]) == 2
    err = capsys.readouterr().err
    assert err.startswith("gaft export: ") and "backbone.weights_sha256" in err
    assert main(["export", "--backbone.name", "tiny", "--backbone.img_size", str(SIZE), *common]) == 2
    err = capsys.readouterr().err
    assert "adapter: lora.safetensors (sha256" in err and "in the probe, none here" in err
    assert main(["export", "--backbone.name", "tiny", "--backbone.img_size", "28", "--adapter", str(setup["adapter"]),
                 *common]) == 2
    assert "backbone.architecture.img_size: 42 in the probe, 28 here" in capsys.readouterr().err
    assert not (tmp_path / "det").exists()


def test_a_bundle_refuses_tensors_of_another_backbone_naming_what_differs(setup, tmp_path):
    bundle = read_bundle(setup["bundle"])
    record = json.loads(json.dumps(bundle.record))
    record["backbone"]["architecture"]["depth"] = 3
    record["backbone"]["architecture"]["embed_dim"] = 48
    with pytest.raises(BundleError, match="do not fit the recorded backbone") as info:
        build_network(type(bundle)(record=record, tensors=bundle.tensors, source=bundle.source))
    message = str(info.value)
    assert "pos_embed: [1, 10, 32] in the bundle, [1, 10, 48]" in message
    assert "missing in the bundle: blocks.2" in message
    # an edited detector.json no longer describes the tensors: refused, naming the key
    copy = tmp_path / "edited"
    shutil.copytree(setup["bundle"], copy)
    edited = json.loads((copy / "detector.json").read_text())
    edited["probe"]["threshold"] = -100.0
    (copy / "detector.json").write_text(json.dumps(edited))
    with pytest.raises(BundleError, match="probe.threshold"):
        HazardDetector.load(copy)
    with pytest.raises(BundleError, match="no detector bundle"):
        HazardDetector.load(tmp_path / "nothing")


def test_the_safetensors_file_alone_is_a_bundle(setup, tmp_path):
    alone = tmp_path / "my_detector.safetensors"
    shutil.copy(setup["bundle"] / "detector.safetensors", alone)
    a, b = HazardDetector.load(alone)(setup["frames"][:3]), HazardDetector.load(setup["bundle"])(setup["frames"][:3])
    np.testing.assert_array_equal(a.probability, b.probability)


def test_detector_takes_one_frame_a_batch_or_a_list_of_sizes(setup):
    detector = HazardDetector.load(setup["bundle"])
    frames = setup["frames"]
    one = detector(frames[0])
    assert one.probability.shape == (1,) and one.alarm.shape == (1,) and one.heatmap.shape == (1, 3, 3)
    assert one.alarm.dtype == bool and one.probability.dtype == np.float32 and len(one) == 1
    batch = detector(np.stack(frames[:4]))
    np.testing.assert_allclose(batch.probability[:1], one.probability, atol=1e-6)
    mixed = detector([frames[0], np.ascontiguousarray(np.pad(frames[1], ((0, 20), (10, 10), (0, 0))))])
    assert mixed.probability.shape == (2,)
    with pytest.raises(ValueError, match="uint8 RGB"):
        detector(frames[0].astype(np.float32))
    with pytest.raises(ValueError, match="uint8 RGB"):
        detector(frames[0][..., :1])


# the torch preprocessing and ONNX ---------------------------------------------------------------


@pytest.mark.parametrize("shape", [(48, 64), (84, 120), (360, 480), (30, 40)])
def test_torch_preprocessing_matches_the_opencv_path(setup, shape):
    detector = HazardDetector.load(setup["bundle"])
    module = detector.torch_module
    rng = np.random.default_rng(1)
    frames = rng.integers(0, 256, size=(3, *shape, 3), dtype=np.uint8)
    expected = np.stack([normalize_rgb(preprocess(rgb=f, size=SIZE, crop=448).rgb) for f in frames])
    got = module.images(torch.from_numpy(frames)).numpy()
    # one grey level, normalised (the smallest std is 0.224): the reproducibility contract promises bits only
    # for reruns of one computation; torch's matrix product and OpenCV's loops sum in other orders, so a
    # value at a rounding boundary may land one level apart (OpenCV enlarges in fixed point: also 1 level)
    lsb = 1.0 / 255.0 / 0.224
    assert np.abs(got - expected).max() <= lsb + 1e-6
    if min(shape) >= SIZE:  # a downscale: OpenCV's own weights and rounding, so off-by-one levels stay rare
        assert np.mean(np.abs(got - expected) > 1e-6) <= 0.01


def test_torch_module_equals_the_opencv_path_on_hazard_frames(setup):
    detector = HazardDetector.load(setup["bundle"])
    frames = setup["frames"]
    with torch.no_grad():
        probability, heatmap = detector.torch_module(torch.from_numpy(np.stack(frames)))
    result = detector(frames)
    # the same network on inputs equal up to a rare grey level (above): probabilities within 1e-5, not bits
    assert np.abs(probability.numpy() - result.probability).max() <= 1e-5
    assert np.abs(heatmap.numpy() - result.heatmap).max() <= 1e-5


def _onnxruntime():
    pytest.importorskip("onnx", reason="onnx is in the optional extra 'deploy' (pip install -e '.[deploy]')")
    return pytest.importorskip("onnxruntime", reason="onnxruntime is in the optional extra 'deploy'")


@pytest.fixture(scope="module")
def onnx_bundle(setup):
    _onnxruntime()
    out = setup["base"] / "detector_onnx"
    assert main(["export", "--backbone.name", "tiny", "--backbone.img_size", str(SIZE), "--adapter",
                 str(setup["adapter"]), "--probe", str(setup["probe"]), "--out", str(out), "--format", "onnx",
                 "--input_size", "[48,64]", "--exporter", "torchscript"]) == 0
    return out


@pytest.mark.parametrize("batch", [1, 4])
def test_onnx_runtime_equals_eager(setup, onnx_bundle, batch):
    ort = _onnxruntime()
    detector = HazardDetector.load(onnx_bundle)
    onnx_record = detector.record["onnx"]
    assert onnx_record["input_size"] == [48, 64] and onnx_record["dynamic"] == ["batch"]
    session = ort.InferenceSession(str(onnx_bundle / onnx_record["file"]), providers=["CPUExecutionProvider"])
    rgb = np.stack(setup["frames"][3 : 3 + batch])
    probability, heatmap, logit = session.run(["probability", "heatmap", "logit"], {"rgb": rgb})
    with torch.no_grad():
        eager_p, eager_h, eager_l = detector.torch_module.with_logit()(torch.from_numpy(rgb))
    assert probability.shape == (batch,) and heatmap.shape == (batch, 3, 3) and logit.shape == (batch,)
    # ONNX Runtime sums in another order than torch: agreement within float32 rounding, not bits
    np.testing.assert_allclose(probability, eager_p.numpy(), atol=1e-4)
    np.testing.assert_allclose(heatmap, eager_h.numpy(), atol=1e-4)
    np.testing.assert_allclose(logit, eager_l.numpy(), atol=1e-4)
    assert onnx_record["exporter"] == "torchscript" and "logit" in onnx_record["outputs"]


def test_onnx_export_without_the_extra_names_it(setup, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "onnx", None)  # import onnx raises ImportError
    assert main(["export", "--backbone.name", "tiny", "--backbone.img_size", str(SIZE), "--adapter",
                 str(setup["adapter"]), "--probe", str(setup["probe"]), "--out", str(tmp_path / "d"), "--format",
                 "onnx", "--input_size", "[48,64]"]) == 2
    assert "optional extra 'deploy'" in capsys.readouterr().err


def test_loading_a_bundle_imports_neither_lightning_nor_the_training_code(setup):
    code = (
        "import sys, numpy as np\n"
        "from gaft.deploy import HazardDetector\n"
        f"det = HazardDetector.load({str(setup['bundle'])!r})\n"
        "det(np.zeros((48, 64, 3), np.uint8))\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('lightning', 'pytorch_lightning', 'torchmetrics')"
        " or m.startswith(('gaft.modules', 'gaft.pipelines', 'gaft.evaluation.protocol')))\n"
        "print(bad)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_detector_module_is_a_plain_module_of_the_network(setup):
    detector = HazardDetector.load(setup["bundle"])
    assert isinstance(detector.torch_module, DetectorModule) and detector.torch_module.network is detector.network


def test_the_package_exposes_the_detector():
    import gaft
    from gaft.deploy import HazardDetector

    assert gaft.HazardDetector is HazardDetector and "HazardDetector" in gaft.__all__
    with pytest.raises(AttributeError, match="no attribute 'Nothing'"):
        gaft.Nothing  # noqa: B018
