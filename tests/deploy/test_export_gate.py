"""The export gate (``gaft export --check``), fixed-size graphs without Resize, int8 graphs through the gate."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from gaft.adapters import ADAPTERS
from gaft.adapters.io import backbone_record, save_adapter
from gaft.backbone import BackboneConfig
from gaft.cli import main
from gaft.deploy import HazardDetector
from gaft.deploy.provenance import adapter_provenance, now
from gaft.evaluation.deploy_probe import DeployableProbe, load_probe, save_probe
from gaft.pipelines.export import ExportError, build_network, export_detector
from gaft.pipelines.export_gate import CheckSet, GateBudget, network_logits
from gaft.pipelines.onnx_export import export_graph, graph_ops

SIZE = 28
SHAPE = (32, 40)  # the camera's frames: every graph is exported for this size
BACKBONE = BackboneConfig(name="tiny", img_size=SIZE)

pytestmark = [pytest.mark.filterwarnings("ignore::gaft.backbone.RandomInitWarning"),
              pytest.mark.usefixtures("one_thread", "plain_argv")]


def _hazard_set(root: Path) -> Path:
    """Two failure sequences (normal approach frames, then hazards) and two normal traversals, 32×40 PNGs."""
    rng = np.random.default_rng(0)
    (root / "img").mkdir(parents=True)
    lines = ["path,label,scenario,sequence"]
    rows = [("log-run0", [0, 0, 1, 1, 1]), ("protrusion-run0", [0, 1, 1, 1]), ("traverse0", [0] * 6),
            ("traverse1", [0] * 6)]
    for sequence, labels in rows:
        for i, label in enumerate(labels):
            name = f"img/{sequence}-{i}.png"
            image = rng.integers(30, 200, size=(*SHAPE, 3), dtype=np.uint8)
            if label:
                image[20:26, 4:36] = (210, 220, 230)
            cv2.imwrite(str(root / name), image)
            scenario = sequence.split("-")[0] if label else ""
            lines.append(f"{name},{label},{scenario},{sequence}")
    (root / "manifest.csv").write_text("\n".join(lines) + "\n")
    return root


@pytest.fixture(scope="module")
def parts(tmp_path_factory):
    """A LoRA adapter, a probe for it whose threshold sits in the widest gap of its logits on the set, the set."""
    pytest.importorskip("onnxruntime")
    base = tmp_path_factory.mktemp("gate")
    hazard = _hazard_set(base / "hazard")
    adapter = ADAPTERS.build({"name": "lora_qkv", "init_args": {"r": 4}}).inject(BACKBONE.build())
    with torch.no_grad(), torch.random.fork_rng():
        torch.manual_seed(1)
        for _, param in adapter.named_parameters():
            param.normal_(0.0, 0.5)
    adapter_file = save_adapter(base / "lora.safetensors", adapter, BACKBONE)
    rng = np.random.default_rng(0)
    probe = DeployableProbe(weight=rng.normal(size=32).astype(np.float32), bias=0.0, threshold=0.0,
                            threshold_by="cv", estimate={})
    record = {"format": "gaft-probe", "version": 1, "pooling": "rollout", "dim": 32, "threshold": 0.0,
              "threshold_by": "cv", "estimate": {}, "preprocess": {"size": SIZE, "crop": 448},
              "provenance": {"backbone": backbone_record(BACKBONE), "adapter": adapter_provenance(adapter_file),
                             "hazard": None, "gaft_version": "test", "date": now()}}
    save_probe(base / "probe", probe, record)
    eager, _ = build_network(BACKBONE, adapter_file, load_probe(base / "probe"), merge=False)
    logits = np.sort(network_logits(eager, CheckSet.load(hazard).frames, SIZE, 448))
    gaps = np.diff(logits[5:-5])  # a cut between two frames far apart: int8 noise cannot flip a decision
    probe.threshold = record["threshold"] = float(logits[5 + np.argmax(gaps)] + gaps.max() / 2)
    save_probe(base / "probe", probe, record)
    return {"base": base, "hazard": hazard, "adapter": adapter_file, "probe": base / "probe"}


def _export(parts, out: Path, *extra: str) -> int:
    return main(["export", "--backbone.name", "tiny", "--backbone.img_size", str(SIZE), "--adapter",
                 str(parts["adapter"]), "--probe", str(parts["probe"]), "--out", str(out), "--format", "onnx",
                 "--input_size", f"[{SHAPE[0]},{SHAPE[1]}]", "--exporter", "torchscript", *extra])


@pytest.fixture(scope="module")
def gated(parts):
    out = parts["base"] / "detector"
    assert _export(parts, out, "--check", str(parts["hazard"]), "--quantize", "int8", "--alarm", "1/1") == 0
    return out


def test_the_gate_compares_every_form_with_the_eager_model_and_records_it(parts, gated):
    record = json.loads((gated / "detector.json").read_text())
    check = record["check"]
    assert check["passed"] and check["frames"] == 21 and check["alarm"] == "1/1"
    assert set(check["forms"]) == {"bundle", "onnx", "onnx_int8"}
    eager = check["eager"]
    assert eager["events"] == 2
    for name in ("bundle", "onnx"):  # float32 everywhere: another summation order, merged LoRA, same decisions
        form = check["forms"][name]
        assert form["max_abs_logit_delta"] <= 1e-4 and form["decision_changes"] == 0
        assert form["event_recall"] == eager["event_recall"]
        assert form["false_alarms_per_1k"] == eager["false_alarms_per_1k"]
    int8 = check["forms"]["onnx_int8"]
    assert 0 < int8["max_abs_logit_delta"] <= GateBudget().max_logit_delta_int8  # quantised: close, not equal
    assert check["budget"] == json.loads(json.dumps(GateBudget().__dict__))
    assert record["onnx_int8"]["file"] == "detector.int8.onnx" and record["onnx_int8"]["bytes"] > 0
    # every graph is the camera's fixed size, with the position grid resampled once: no Resize node
    for file in ("detector.onnx", "detector.int8.onnx"):
        assert "Resize" not in graph_ops(gated / file)
    assert "DynamicQuantizeLinear" in graph_ops(gated / "detector.int8.onnx")
    HazardDetector.load(gated)  # both graph hashes check out


class _Shifted(nn.Module):
    """A planted error: the graph's logit one unit above the model's."""

    def __init__(self, module: nn.Module) -> None:
        super().__init__()
        self.module = module

    def forward(self, rgb):
        probability, heatmap, logit = self.module(rgb)
        return probability, heatmap, logit + 1.0


def test_a_graph_with_a_planted_error_fails_the_export_and_nothing_is_written(parts, gated, tmp_path, monkeypatch,
                                                                              capsys):
    out = tmp_path / "detector"
    shutil.copytree(gated, out)  # an earlier good export stays as it was
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    from gaft.deploy.network import DetectorModule

    with_logit = DetectorModule.with_logit
    monkeypatch.setattr(DetectorModule, "with_logit", lambda self: _Shifted(with_logit(self)))
    monkeypatch.setattr(_Shifted, "with_logit", lambda self: self, raising=False)
    assert _export(parts, out, "--check", str(parts["hazard"])) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("gaft export: the export gate failed on ")
    assert "onnx: max |Δlogit| 1 > 0.001" in err[0] and "nothing was written" in err[0]
    assert "bundle:" not in err[0]  # the bundle itself is fine
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # no temporary file left either


def test_the_gate_refuses_a_set_of_another_camera_size(parts, tmp_path, capsys):
    assert main(["export", "--backbone.name", "tiny", "--backbone.img_size", str(SIZE), "--adapter",
                 str(parts["adapter"]), "--probe", str(parts["probe"]), "--out", str(tmp_path / "d"), "--format",
                 "onnx", "--input_size", "[48,64]", "--exporter", "torchscript", "--check",
                 str(parts["hazard"])]) == 2
    assert "frames of 32x40 px, the graph takes 48x64" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()


def test_a_budget_out_of_range_is_refused():
    with pytest.raises(ValueError, match=r"--budget.max_logit_delta must be a finite number >= 0, got -1"):
        GateBudget(max_logit_delta=-1)


class _Resizing(nn.Module):
    def forward(self, rgb):
        x = F.interpolate(rgb.permute(0, 3, 1, 2).float(), size=(8, 8), mode="bicubic")
        return x.mean((1, 2, 3)), x[:, 0], x.sum((1, 2, 3))


class _Graph:
    def with_logit(self):
        return _Resizing()


def test_a_graph_that_resizes_inside_is_refused(tmp_path):
    with pytest.raises(ExportError, match="Resize node"):
        export_graph(_Graph(), tmp_path / "g.onnx", (16, 16), exporter="torchscript")
    assert not (tmp_path / "g.onnx").exists()


@pytest.mark.e2e
def test_the_dynamo_exporter_writes_an_equal_graph(parts, tmp_path):
    ort = pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    out = tmp_path / "detector"
    result = export_detector(out, BACKBONE, parts["probe"], parts["adapter"], format="onnx", input_size=SHAPE,
                             exporter="dynamo")
    assert result.record["onnx"]["exporter"] == "dynamo" and "Resize" not in graph_ops(out / "detector.onnx")
    frames = np.stack(CheckSet.load(parts["hazard"]).frames[:3])
    logit = ort.InferenceSession(str(out / "detector.onnx")).run(["logit"], {"rgb": frames})[0]
    detector = HazardDetector.load(out)
    with torch.no_grad():
        eager = detector.torch_module.with_logit()(torch.from_numpy(frames))[2].numpy()
    np.testing.assert_allclose(logit, eager, atol=1e-4)  # another exporter's graph: float32 rounding, not bits
