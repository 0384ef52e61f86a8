"""Records checked against their files: probe and bundle records, one schema, graph hashes, crash-safe writes.

Every refusal is a ``UserError`` whose one-line message names the file and the key. The probe and bundle
here are made without fitting (a random probe for the tiny backbone), so each case costs a file read.
"""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save as save_safetensors_bytes

from gaft.adapters.io import backbone_record
from gaft.backbone import BackboneConfig
from gaft.deploy import BundleError, DeviceError, HazardDetector, read_bundle
from gaft.deploy.provenance import now
from gaft.errors import UserError
from gaft.evaluation.deploy_probe import DeployableProbe, ProbeFileError, load_probe, save_probe
from gaft.pipelines.export import ExportError, export_detector

SIZE = 28
BACKBONE = BackboneConfig(name="tiny", img_size=SIZE)

pytestmark = [pytest.mark.filterwarnings("ignore::gaft.backbone.RandomInitWarning"),
              pytest.mark.usefixtures("one_thread")]


def _record(dim: int = 32) -> dict:
    return {"format": "gaft-probe", "version": 1, "pooling": "rollout", "dim": dim, "threshold": 0.25,
            "threshold_by": "cv", "estimate": {"f2": 0.5}, "preprocess": {"size": SIZE, "crop": 448},
            "provenance": {"backbone": backbone_record(BACKBONE), "adapter": None, "hazard": None,
                           "gaft_version": "test", "date": now()}}


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """A random probe for the tiny backbone and its exported bundle with an ONNX graph."""
    pytest.importorskip("onnxruntime")
    base = tmp_path_factory.mktemp("records")
    rng = np.random.default_rng(0)
    probe = DeployableProbe(weight=rng.normal(size=32).astype(np.float32), bias=0.1, threshold=0.25,
                            threshold_by="cv", estimate={"f2": 0.5})
    save_probe(base / "probe", probe, _record())
    export_detector(base / "det", BACKBONE, base / "probe", format="onnx", input_size=(32, 40),
                    exporter="torchscript")
    return base


def _raw(weights: Path) -> tuple[dict, dict]:
    with safe_open(str(weights), framework="pt") as handle:
        return json.loads(handle.metadata()["gaft"]), {k: handle.get_tensor(k) for k in handle.keys()}


def _rewrite(src: Path, dst: Path, weights_name: str, record_name: str, record_fn=None, tensors_fn=None) -> Path:
    """A copy of ``src`` whose header and JSON records (kept equal) and tensors are changed as given."""
    shutil.copytree(src, dst)
    record, tensors = _raw(dst / weights_name)
    if record_fn:
        record_fn(record)
    if tensors_fn:
        tensors_fn(tensors)
    text = json.dumps(record)
    (dst / weights_name).write_bytes(save_safetensors_bytes(tensors, metadata={"gaft": text}))
    (dst / record_name).write_text(text)
    return dst


def _probe_copy(made, tmp_path, record_fn=None, tensors_fn=None) -> Path:
    return _rewrite(made / "probe", tmp_path / "probe", "probe.safetensors", "probe.json", record_fn, tensors_fn)


def _bundle_copy(made, tmp_path, record_fn=None, tensors_fn=None) -> Path:
    return _rewrite(made / "det", tmp_path / "det", "detector.safetensors", "detector.json", record_fn, tensors_fn)


# the probe -----------------------------------------------------------------------------------------


def test_a_probe_json_that_differs_from_the_weights_header_is_refused(made, tmp_path):
    copy = tmp_path / "probe"
    shutil.copytree(made / "probe", copy)
    edited = json.loads((copy / "probe.json").read_text())
    edited["threshold"] = 5.0  # the weights' header still says 0.25
    (copy / "probe.json").write_text(json.dumps(edited))
    with pytest.raises(ProbeFileError, match=r"threshold: 0\.25 in the safetensors header, 5\.0 in probe\.json"):
        load_probe(copy)
    (copy / "probe.json").unlink()  # a fit killed before its JSON: the header is the record
    assert load_probe(copy).threshold == 0.25


def test_a_truncated_probe_json_and_a_probe_of_another_width_are_one_line(made, tmp_path):
    copy = tmp_path / "probe"
    shutil.copytree(made / "probe", copy)
    (copy / "probe.json").write_text((copy / "probe.json").read_text()[:50])
    with pytest.raises(ProbeFileError, match=r"probe\.json: not a readable JSON record"):
        load_probe(copy)
    narrow = _rewrite(made / "probe", tmp_path / "narrow", "probe.safetensors", "probe.json",
                      lambda r: r.update(dim=16), lambda t: t.update(weight=t["weight"][:16].clone()))
    with pytest.raises(ExportError, match="the probe has dim 16, the backbone's width is 32"):
        export_detector(tmp_path / "det", BACKBONE, narrow)


@pytest.mark.parametrize("change, message", [
    (lambda r: r.update(threshold="high"), "key 'threshold': expected a finite number, got 'high'"),
    (lambda r: r.update(threshold=None), "key 'threshold': expected a finite number, got None"),
    (lambda r: r.update(threshold=math.nan), "key 'threshold': expected a finite number, got nan"),
    (lambda r: r.update(threshold=-math.inf), "key 'threshold': expected a finite number, got -inf"),
    (lambda r: r.pop("threshold"), "key 'threshold' is missing"),
    (lambda r: r.update(dim="abc"), "key 'dim': expected an integer >= 1, got 'abc'"),
    (lambda r: r.update(pooling="max"), "key 'pooling': expected one of 'rollout', 'mean', 'cls', got 'max'"),
    (lambda r: r["preprocess"].update(size=0), "key 'preprocess.size': expected an integer >= 1, got 0"),
    (lambda r: r.update(provenance="x"), "key 'provenance': expected an object, got 'x'"),
])
def test_every_probe_field_is_validated_by_the_schema_with_its_key(made, tmp_path, change, message):
    with pytest.raises(ProbeFileError) as info:
        load_probe(_probe_copy(made, tmp_path, record_fn=change))
    text = str(info.value)
    assert message in text and "probe.json" in text and "\n" not in text


@pytest.mark.parametrize("change, message", [
    (lambda t: t.update(bias=torch.zeros(0)), "tensor 'bias' has shape [0], expected [1]"),
    (lambda t: t.update(extra=torch.zeros(3)), "unexpected tensor 'extra'"),
    (lambda t: t.update(weight=torch.zeros(31)), "tensor 'weight' has shape [31], expected [32]"),
    (lambda t: t["weight"].__setitem__(3, math.nan), "non-finite values (NaN or inf) in tensor(s) weight"),
])
def test_probe_tensors_must_be_the_four_of_a_probe_with_their_shapes_and_finite(made, tmp_path, change, message):
    with pytest.raises(ProbeFileError, match=None) as info:
        load_probe(_probe_copy(made, tmp_path, tensors_fn=change))
    assert message in str(info.value)


def test_a_non_finite_probe_is_refused_where_it_enters(tmp_path):
    probe = DeployableProbe(weight=np.ones(32, np.float32), bias=0.0, threshold=math.nan, threshold_by="cv",
                            estimate={})
    with pytest.raises(ProbeFileError, match="key 'threshold' must be a finite number, got nan"):
        save_probe(tmp_path / "p", probe, _record())
    probe.threshold, probe.weight[0] = 0.0, np.inf
    with pytest.raises(ProbeFileError, match="tensor.s. weight"):
        save_probe(tmp_path / "p", probe, _record())
    assert not (tmp_path / "p").exists()


# the bundle ----------------------------------------------------------------------------------------


def test_a_graph_that_is_not_the_exported_one_is_refused_on_load(made, tmp_path):
    copy = tmp_path / "det"
    shutil.copytree(made / "det", copy)
    assert HazardDetector.load(copy).record["onnx"]["sha256"]
    (copy / "detector.onnx").write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(BundleError, match=r"detector\.onnx: sha256 .* differs from the .* recorded in detector\.json"):
        HazardDetector.load(copy)
    (copy / "detector.onnx").unlink()
    with pytest.raises(BundleError, match="missing, although the bundle's record describes it"):
        read_bundle(copy)
    # the weights file alone is a bundle without its graphs
    alone = tmp_path / "alone.safetensors"
    shutil.copy(copy / "detector.safetensors", alone)
    assert HazardDetector.load(alone).threshold == 0.25


@pytest.mark.parametrize("change, message", [
    (lambda r: r.update(backbone="tiny"), "key 'backbone': expected an object, got 'tiny'"),
    (lambda r: r["backbone"]["architecture"].update(patch_size=0),
     "key 'backbone.architecture.patch_size': expected an integer >= 1, got 0"),
    (lambda r: r["backbone"]["architecture"].update(patch_size=5),
     "key 'backbone.architecture.img_size': 28 is not a multiple of patch_size 5"),
    (lambda r: r["probe"].update(pooling="max"), "key 'probe.pooling': expected one of"),
    (lambda r: r["probe"].update(threshold=None), "key 'probe.threshold': expected a finite number, got None"),
    (lambda r: r["probe"].pop("threshold"), "key 'probe.threshold' is missing"),
    (lambda r: r["probe"].update(dim="abc"), "key 'probe.dim': expected an integer >= 1, got 'abc'"),
    (lambda r: r["probe"].update(probability_threshold=0.9), "is not σ(probe.threshold)"),
    (lambda r: r["preprocess"].update(std=[0.2, 0.0, 0.2]), "key 'preprocess.std': expected a list of 3 values"),
    (lambda r: r["onnx"].update(sha256="abc"), "key 'onnx.sha256': expected a sha256"),
    (lambda r: r.update(version=2), "detector format version 2; this gaft reads 1"),
])
def test_every_bundle_field_is_validated_by_the_schema_with_its_key(made, tmp_path, change, message):
    with pytest.raises(BundleError) as info:
        HazardDetector.load(_bundle_copy(made, tmp_path, record_fn=change))
    text = str(info.value)
    assert message in text and "\n" not in text and isinstance(info.value, UserError)


@pytest.mark.parametrize("change, message", [
    (lambda t: t.update({"probe.bias": torch.zeros(0)}), "probe.bias: [0] in the bundle, [1] expected"),
    (lambda t: t.update({"extra.x": torch.zeros(1)}), "not in a detector bundle: extra.x"),
    (lambda t: t["backbone.blocks.0.attn.qkv.weight"].__setitem__((0, 0), math.nan),
     "non-finite values (NaN or inf) in tensor(s) backbone.blocks.0.attn.qkv.weight"),
])
def test_bundle_tensors_are_checked_for_shape_extras_and_finiteness(made, tmp_path, change, message):
    with pytest.raises(BundleError) as info:
        HazardDetector.load(_bundle_copy(made, tmp_path, tensors_fn=change))
    assert message in str(info.value)


def test_export_refuses_a_nan_backbone_weight_naming_it(made, tmp_path, monkeypatch):
    from gaft.backbone import VisionTransformer

    build = BackboneConfig.build

    def poisoned(self, *args, **kwargs):
        model: VisionTransformer = build(self, *args, **kwargs)
        with torch.no_grad():
            model.blocks[1].mlp.fc1.weight[0, 0] = math.nan
        return model

    monkeypatch.setattr(BackboneConfig, "build", poisoned)
    with pytest.raises(BundleError, match=r"backbone\.blocks\.1\.mlp\.fc1\.weight"):
        export_detector(tmp_path / "det", BACKBONE, made / "probe")
    assert not (tmp_path / "det").exists()


def test_cuda_without_cuda_is_one_line(made):
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    with pytest.raises(DeviceError, match=r"^--device cuda: no CUDA GPU is available to this torch .*--device cpu$"):
        HazardDetector.load(made / "det", device="cuda")
    with pytest.raises(DeviceError, match="not a torch device"):
        HazardDetector.load(made / "det", device="gpu")


# writes that a crash cannot leave half done ------------------------------------------------------------


def test_a_refused_export_leaves_the_previous_bundle_untouched(made, tmp_path):
    copy = tmp_path / "det"
    shutil.copytree(made / "det", copy)
    before = {p.name: p.read_bytes() for p in copy.iterdir()}
    with pytest.raises(ExportError, match="--quantize int8 needs --format onnx and --check"):
        export_detector(copy, BACKBONE, made / "probe", format="onnx", input_size=(32, 40), quantize="int8")
    assert {p.name: p.read_bytes() for p in copy.iterdir()} == before


KILL = """
import os, signal, sys
import gaft.deploy.bundle as bundle
from gaft.backbone import BackboneConfig
from gaft.pipelines.export import export_detector
write = bundle.atomic_write
def killed(path, data):
    if path.name == sys.argv[2]:
        os.kill(os.getpid(), signal.SIGKILL)  # as a supervisor or the OOM killer would, mid-export
    return write(path, data)
bundle.atomic_write = killed
export_detector(sys.argv[1], BackboneConfig(name="tiny", img_size=28), sys.argv[3], format="bundle")
"""
KILL_POINTS = ("detector.safetensors",)  # a real SIGKILL; the later point is simulated in-process below


@pytest.fixture(scope="module")
def runs(made, tmp_path_factory):
    """The subprocess cases, started at once (each pays an interpreter start): two killed exports, one CLI."""
    base = tmp_path_factory.mktemp("runs")
    procs = {}
    for point in KILL_POINTS:
        shutil.copytree(made / "det", base / point)  # an earlier ONNX export: its graph and records
        procs[point] = subprocess.Popen([sys.executable, "-c", KILL, str(base / point), point, str(made / "probe")],
                                        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    shutil.copytree(made / "probe", base / "probe")
    edited = json.loads((base / "probe" / "probe.json").read_text())
    edited["threshold"] = 5.0
    (base / "probe" / "probe.json").write_text(json.dumps(edited))
    procs["cli"] = subprocess.Popen([sys.executable, "-m", "gaft", "export", "--backbone.name", "tiny",
                                     "--backbone.img_size", str(SIZE), "--probe", str(base / "probe"), "--out",
                                     str(base / "cli_det")], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    done = {name: (proc.wait(timeout=300), *proc.communicate()) for name, proc in procs.items()}
    return base, done


def test_a_sigkill_mid_export_never_leaves_a_record_beside_other_files(runs):
    base, done = runs
    copy = base / "detector.safetensors"
    assert done["detector.safetensors"][0] == -9, done["detector.safetensors"][2]
    # killed while writing the weights: the old records went first, so there is no bundle, not an old record
    # beside a new graph or new weights
    with pytest.raises(BundleError, match="no detector bundle here"):
        read_bundle(copy)
    assert not (copy / "detector.onnx").exists()  # the old graph went with its record


class _Killed(BaseException):
    """Stands for a kill: nothing after it runs (the export's clean-up only removes its temporary files)."""


def test_an_export_stopped_before_its_json_leaves_the_weights_header_as_the_record(made, tmp_path, monkeypatch):
    import gaft.deploy.bundle as bundle_module

    copy = tmp_path / "det"
    shutil.copytree(made / "det", copy)  # an earlier ONNX export
    write = bundle_module.atomic_write

    def stopped(path, data):
        if Path(path).name == "detector.json":
            raise _Killed
        return write(path, data)

    monkeypatch.setattr(bundle_module, "atomic_write", stopped)
    with pytest.raises(_Killed):
        export_detector(copy, BACKBONE, made / "probe", format="bundle")
    bundle = read_bundle(copy)  # the header describes what is beside it: no graph any more
    assert "onnx" not in bundle.record and not (copy / "detector.json").exists()
    assert not (copy / "detector.onnx").exists() and not list(copy.glob(".*"))


def test_export_cli_refusals_are_one_line_with_exit_code_2(runs):
    base, done = runs
    code, _, err = done["cli"]
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("gaft export: ") and "threshold: 0.25 in the safetensors" in lines[0]
    assert not (base / "cli_det").exists()
