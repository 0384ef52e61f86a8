"""``gaft export``: backbone weights + adapter file + deployable probe → one detector bundle (and an ONNX graph).

1. The probe's record (``probe.json``) must name the backbone and adapter given here: the backbone's preset,
   architecture and weights sha256, the adapter file's sha256 and config; otherwise the export is refused,
   naming every key that differs (:func:`check_provenance`).
2. The backbone is built from its weights and the adapter loaded (:func:`gaft.adapters.io.load_adapter`).
   LoRA is merged into the weights and its wrappers removed (peft's ``merge_and_unload``), so the bundle
   holds a plain ViT; VPT prompts and AdaptFormer branches stay as modules, recorded by their config.
3. The bundle (:mod:`gaft.deploy.bundle`) gets the network, the probe's threshold and estimate, the
   preprocessing (size and crop of the probe's features, ImageNet statistics) and the provenance.
   ``format="onnx"`` also writes ``detector.onnx`` (:mod:`gaft.pipelines.onnx_export`): uint8 RGB
   ``[B, H, W, 3]`` for one camera resolution (``input_size``; batch dynamic) → ``probability [B]``,
   ``heatmap [B, h, w]``, ``logit [B]``, preprocessing inside the graph; ``quantize="int8"`` adds
   ``detector.int8.onnx``. They need the optional extra ``deploy``.
4. With ``check`` (a hazard set), the export gate (:mod:`gaft.pipelines.export_gate`) compares the eager
   model, the bundle and every graph on it; the comparison goes into the record, and a form outside the
   budgets fails the export. An int8 graph is exported only through the gate.
5. Everything is computed and checked first (graphs into hidden temporary files in ``out``), then the
   bundle is committed with its records last (:func:`gaft.deploy.bundle.commit_bundle`): a refused or
   failed export leaves ``out`` as it was, a killed one never a record beside files it does not describe.
"""

from __future__ import annotations

import secrets
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from gaft.adapters.io import backbone_record, load_adapter
from gaft.backbone import BackboneConfig
from gaft.data.preprocess import IMAGENET_MEAN, IMAGENET_STD
from gaft.deploy.bundle import (
    INT8_FILE,
    ONNX_FILE,
    RECORD_FILE,
    WEIGHTS_FILE,
    Bundle,
    bundle_record,
    bundle_tensors,
    commit_bundle,
    read_bundle,
)
from gaft.deploy.bundle import build_network as read_network
from gaft.deploy.network import DetectorModule, DetectorNetwork
from gaft.deploy.provenance import adapter_provenance, now, require_adapter_json
from gaft.evaluation.deploy_probe import DeployableProbe, load_probe
from gaft.io import file_sha256
from gaft.pipelines.export_gate import CheckSet, GateBudget, gate_failure, run_gate
from gaft.pipelines.onnx_export import ONNX_OPSET, QUANTIZE, ExportError, export_graph, quantize_int8, require_onnx
from gaft.records import differences
from gaft.version import __version__

EXPORT_FORMATS = ("bundle", "onnx")


def check_provenance(probe: DeployableProbe, backbone: BackboneConfig, adapter_file: str | Path | None,
                     weights_sha256: str | None = None) -> None:
    """Refuse a probe fitted on another backbone or adapter, naming every differing key."""
    recorded = probe.provenance
    saved_backbone = dict(recorded.get("backbone") or {})
    saved_backbone.pop("weights", None)  # a file name is a hint; the hash is the identity
    wanted_backbone = backbone_record(backbone, weights_sha256)
    wanted_backbone.pop("weights")
    lines = differences(saved_backbone, wanted_backbone, "backbone.{key}: {recorded} in the probe, {requested} here")
    saved_adapter, wanted_adapter = recorded.get("adapter"), adapter_provenance(adapter_file)
    if (saved_adapter is None) != (wanted_adapter is None):
        def describe(a):
            return "none" if a is None else f"{a['file']} (sha256 {a['sha256'][:12]}…)"
        lines.append(f"adapter: {describe(saved_adapter)} in the probe, {describe(wanted_adapter)} here")
    elif saved_adapter is not None:
        pick = ("sha256", "spec")
        lines += differences({k: saved_adapter.get(k) for k in pick}, {k: wanted_adapter.get(k) for k in pick},
                             "adapter.{key}: {recorded} in the probe, {requested} here")
    if lines:
        made_with = (recorded.get("backbone") or {}).get("weights") or "random init"
        adapter = (saved_adapter or {}).get("file") or "no adapter"
        raise ExportError(f"{probe.source} was fitted on another backbone or adapter (weights {made_with}, "
                          f"{adapter}); pass the ones it was fitted on. What differs:\n  " + "\n  ".join(lines))


def build_network(backbone: BackboneConfig, adapter_file: str | Path | None, probe: DeployableProbe,
                  merge: bool = True) -> tuple[DetectorNetwork, dict[str, Any] | None]:
    """The detector network (LoRA merged and unwrapped; other adapters kept) and the bundle's adapter entry.

    ``merge=False`` gives the model as trained (the export gate's reference): LoRA left unmerged.
    """
    entry = None
    if adapter_file is None:
        model = backbone.build()
    else:
        adapter = load_adapter(adapter_file, backbone)
        provenance = adapter_provenance(adapter_file)
        entry = {"file": provenance["file"], "sha256": provenance["sha256"],
                 "num_parameters": provenance["num_parameters"], "kept": None, "merged": None}
        if adapter.mergeable and merge:  # the Adapter contract decides, not the class
            adapter.merge()
            entry["merged"] = adapter.config()
            model = adapter.remove()  # the original linears, now holding W + α·B A
        else:
            entry["kept"] = adapter.config()
            model = adapter.backbone
    if probe.dim != model.embed_dim:
        raise ExportError(f"{probe.source}: the probe has dim {probe.dim}, the backbone's width is {model.embed_dim}")
    model.fix_grid(model.grid_size)  # the bundle's and the graph's one size: another is refused, not resampled
    network = DetectorNetwork(model, torch.from_numpy(probe.weight.copy()), torch.tensor([probe.bias]), probe.pooling)
    network.requires_grad_(False)
    return network.eval(), entry


@dataclass
class ExportResult:
    out: Path
    files: list[Path]
    record: dict[str, Any]
    check: dict[str, Any] | None = field(default=None)


def _refuse_request(format: str, input_size, quantize: str | None, check) -> None:
    if format not in EXPORT_FORMATS:
        raise ExportError(f"format must be one of {', '.join(EXPORT_FORMATS)}, got {format!r}")
    if format == "onnx":
        require_onnx()
        if input_size is None:
            raise ExportError("--format onnx needs --input_size [H, W], the camera's resolution (the graph fixes "
                              "height and width; the batch stays dynamic)")
    if quantize is not None:
        if quantize not in QUANTIZE:
            raise ExportError(f"--quantize must be one of {', '.join(QUANTIZE)}, got {quantize!r}")
        if format != "onnx" or check is None:
            raise ExportError("--quantize int8 needs --format onnx and --check HAZARD_SET: an int8 graph is kept "
                              "only when the export gate shows it behaves like the trained model")


def _bundle_parts(probe_file: DeployableProbe, backbone: BackboneConfig, weights_sha256: str | None
                  ) -> dict[str, Any]:
    """The bundle's record entries (adapter, probe, preprocessing, provenance) for :func:`bundle_record`."""
    recorded = probe_file.provenance
    pre = probe_file.record["preprocess"]
    return {
        "name": backbone.name,
        "probe": {"threshold": probe_file.threshold, "threshold_by": probe_file.threshold_by,
                  "threshold_rule": probe_file.threshold_rule, "estimate": probe_file.estimate,
                  "method": probe_file.record.get("method")},
        "preprocess": {"size": int(pre["size"]), "crop": int(pre["crop"]), "mean": IMAGENET_MEAN.tolist(),
                       "std": IMAGENET_STD.tolist()},
        "provenance": {
            "backbone": backbone_record(backbone, weights_sha256),
            "adapter": recorded.get("adapter"),
            "hazard": recorded.get("hazard"),
            "probe": {"file": probe_file.source.name, "sha256": file_sha256(probe_file.source),
                      "method": probe_file.record.get("method"), "date": recorded.get("date"),
                      "gaft_version": recorded.get("gaft_version")},
            "gaft_version": __version__,
            "date": now(),
            # a probe no better than always-hazard on held-out scenarios (docs/method.md §16): detect prints it
            "warnings": [probe_file.estimate["degenerate"]] if probe_file.estimate.get("degenerate") else [],
        },
    }


def _stage_graphs(network: DetectorNetwork, preprocess: dict[str, Any], out: Path, input_size, opset: int,
                  exporter: str, quantize: str | None, staged: dict[str, Path]) -> dict[str, Any]:
    """Export the graphs into hidden temporary files of ``out`` (``staged``: file name → temporary file)."""
    module = DetectorModule(network, preprocess["size"], preprocess["crop"], preprocess["mean"], preprocess["std"])
    token = secrets.token_hex(4)
    staged[ONNX_FILE] = out / f".{ONNX_FILE}.{token}.tmp"
    records = {"onnx": {**export_graph(module, staged[ONNX_FILE], input_size, opset, exporter), "file": ONNX_FILE}}
    if quantize == "int8":
        staged[INT8_FILE] = out / f".{INT8_FILE}.{token}.tmp"
        records["onnx_int8"] = {**quantize_int8(staged[ONNX_FILE], staged[INT8_FILE], records["onnx"]),
                                "file": INT8_FILE}
    return records


def _gate(check: str | Path, backbone: BackboneConfig, adapter, probe_file: DeployableProbe, tensors, record,
          staged: dict[str, Path], graphs: dict[str, Any], alarm: str, budget: GateBudget | None) -> dict[str, Any]:
    """Run the export gate on the staged bundle and graphs; raise when a form leaves the budgets."""
    check_set = CheckSet.load(check)
    for entry in graphs.values():
        sizes = {tuple(f.shape[:2]) for f in check_set.frames} - {tuple(entry["input_size"])}
        if sizes:
            raise ExportError(f"--check {check}: frames of {sorted(sizes)[0][0]}x{sorted(sizes)[0][1]} px, the "
                              f"graph takes {entry['input_size'][0]}x{entry['input_size'][1]} (--input_size)")
    eager, _ = build_network(backbone, adapter, probe_file, merge=False)
    rebuilt = read_network(Bundle(record=record, tensors=tensors, source=Path(RECORD_FILE)))
    paths = {key: staged[entry["file"]] for key, entry in graphs.items()}
    pre = record["preprocess"]
    report = run_gate(eager, rebuilt, paths, check_set, probe_file.threshold, pre["size"], pre["crop"], alarm, budget)
    if not report["passed"]:
        raise ExportError(gate_failure(report))
    return report


def export_detector(
    out: str | Path,
    backbone: BackboneConfig,
    probe: str | Path,
    adapter: str | Path | None = None,
    format: str = "bundle",
    input_size: tuple[int, int] | None = None,
    opset: int = ONNX_OPSET,
    quantize: str | None = None,
    check: str | Path | None = None,
    alarm: str = "1/1",
    budget: GateBudget | None = None,
    exporter: str = "auto",
    allow_adapter_without_json: bool = False,
) -> ExportResult:
    """Write the detector bundle ``out/`` (and its graphs with ``format="onnx"``); see the module docstring.

    ``allow_adapter_without_json``: accept an adapter file whose ``.json`` record is missing (its header's copy).
    """
    _refuse_request(format, input_size, quantize, check)
    require_adapter_json(adapter, allow_adapter_without_json, ExportError)
    probe_file = load_probe(probe)
    weights_sha256 = backbone.weights_hash()
    check_provenance(probe_file, backbone, adapter, weights_sha256)
    size = int(probe_file.record["preprocess"]["size"])
    if size != int(backbone.img_size):
        raise ExportError(f"{probe_file.source}: the probe's features are {size} px, backbone.img_size is "
                          f"{backbone.img_size}")
    network, adapter_entry = build_network(backbone, adapter, probe_file)
    parts = _bundle_parts(probe_file, backbone, weights_sha256)
    tensors = bundle_tensors(network)  # refuses NaN / inf weights, naming them
    out = Path(out)
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    staged: dict[str, Path] = {}
    try:
        graphs = _stage_graphs(network, parts["preprocess"], out, input_size, opset, exporter, quantize, staged) \
            if format == "onnx" else {}
        record = bundle_record(network, adapter=adapter_entry, extra=graphs, **parts)
        report = None
        if check is not None:
            report = _gate(check, backbone, adapter, probe_file, tensors, record, staged, graphs, alarm, budget)
            record = bundle_record(network, adapter=adapter_entry, extra={**graphs, "check": report}, **parts)
        commit_bundle(out, record, tensors, staged)
    except BaseException:
        for tmp in staged.values():
            tmp.unlink(missing_ok=True)
        if created and not any(out.iterdir()):
            out.rmdir()
        raise
    bundle = read_bundle(out)
    files = [out / WEIGHTS_FILE, out / RECORD_FILE] + [out / g["file"] for g in graphs.values()]
    return ExportResult(out=out, files=files, record=bundle.record, check=report)
