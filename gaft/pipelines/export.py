"""``gaft export``: backbone weights + adapter file + deployable probe → one detector bundle (and an ONNX graph).

1. The probe's record (``probe.json``) must name the backbone and adapter given here: the backbone's preset,
   architecture and weights sha256, the adapter file's sha256 and config; otherwise the export is refused,
   naming every key that differs (:func:`check_provenance`).
2. The backbone is built from its weights and the adapter loaded (:func:`gaft.adapters.io.load_adapter`).
   LoRA is merged into the weights and its wrappers removed (peft's ``merge_and_unload``), so the bundle
   holds a plain ViT; VPT prompts and AdaptFormer branches stay as modules, recorded by their config.
3. The bundle (:mod:`gaft.deploy.bundle`) gets the network, the probe's threshold and estimate, the
   preprocessing (size and crop of the probe's features, ImageNet statistics) and the provenance.
   ``format="onnx"`` also writes ``detector.onnx``: uint8 RGB ``[B, H, W, 3]`` for one camera resolution
   (``input_size``; batch dynamic) → ``probability [B]``, ``heatmap [B, h, w]``, preprocessing inside the
   graph (:class:`gaft.deploy.network.DetectorModule`). It needs the optional extra ``deploy``.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from gaft.adapters.io import backbone_record, load_adapter
from gaft.adapters.lora import LoRAAdapter
from gaft.backbone import BackboneConfig
from gaft.data.preprocess import IMAGENET_MEAN, IMAGENET_STD
from gaft.deploy.bundle import ONNX_FILE, read_bundle, write_bundle
from gaft.deploy.network import DetectorModule, DetectorNetwork
from gaft.deploy.probe_file import ProbeFile, load_probe
from gaft.deploy.provenance import adapter_provenance, now
from gaft.errors import UserError
from gaft.io import file_sha256
from gaft.records import differences
from gaft.version import __version__

EXPORT_FORMATS = ("bundle", "onnx")
ONNX_OPSET = 17
ONNX_OUTPUTS = ("probability", "heatmap")


class ExportError(UserError, ValueError):
    """An export that cannot be made as asked (a probe for another backbone, no ONNX support, ...)."""


def check_provenance(probe: ProbeFile, backbone: BackboneConfig, adapter_file: str | Path | None,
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


def build_network(backbone: BackboneConfig, adapter_file: str | Path | None, probe: ProbeFile
                  ) -> tuple[DetectorNetwork, dict[str, Any] | None]:
    """The detector network (LoRA merged and unwrapped; other adapters kept) and the bundle's adapter entry."""
    entry = None
    if adapter_file is None:
        model = backbone.build()
    else:
        adapter = load_adapter(adapter_file, backbone)
        provenance = adapter_provenance(adapter_file)
        entry = {"file": provenance["file"], "sha256": provenance["sha256"],
                 "num_parameters": provenance["num_parameters"], "kept": None, "merged": None}
        if isinstance(adapter, LoRAAdapter):
            adapter.merge()
            entry["merged"] = adapter.config()
            model = adapter.remove()  # the original linears, now holding W + α·B A
        else:
            entry["kept"] = adapter.config()
            model = adapter.backbone
    network = DetectorNetwork(model, torch.from_numpy(probe.weight.copy()), torch.tensor([probe.bias]), probe.pooling)
    network.requires_grad_(False)
    return network.eval(), entry


def require_onnx():
    """``onnx``, or an :class:`ExportError` naming the optional extra that provides it."""
    try:
        import onnx
    except ImportError as err:
        raise ExportError("--format onnx needs the optional extra 'deploy' (onnx, onnxruntime): "
                          "pip install -e '.[deploy]'") from err
    return onnx


def export_onnx(module: DetectorModule, path: str | Path, input_size: tuple[int, int], opset: int = ONNX_OPSET
                ) -> dict[str, Any]:
    """Write ``module`` as an ONNX graph for uint8 ``[B, H, W, 3]`` (batch dynamic); returns its record."""
    onnx = require_onnx()
    height, width = (int(v) for v in input_size)
    if height < 1 or width < 1:
        raise ExportError(f"input_size must be positive [H, W], got {list(input_size)}")
    # batch 2 while tracing, so no size-1 batch dimension is specialised into the graph
    example = torch.randint(0, 256, (2, height, width, 3), dtype=torch.uint8,
                            generator=torch.Generator().manual_seed(0))
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation and tracer notes
        torch.onnx.export(
            module.eval(), (example,), str(tmp), dynamo=False, opset_version=opset,
            input_names=["rgb"], output_names=list(ONNX_OUTPUTS),
            dynamic_axes={"rgb": {0: "batch"}, "probability": {0: "batch"}, "heatmap": {0: "batch"}},
        )
    onnx.checker.check_model(str(tmp))
    tmp.replace(path)
    return {"file": path.name, "input": "rgb: uint8 RGB [B, H, W, 3]", "input_size": [height, width],
            "outputs": {"probability": "[B] float32", "heatmap": "[B, h, w] float32"}, "dynamic": ["batch"],
            "opset": int(opset), "sha256": file_sha256(path)}


@dataclass
class ExportResult:
    out: Path
    files: list[Path]
    record: dict[str, Any]


def export_detector(
    out: str | Path,
    backbone: BackboneConfig,
    probe: str | Path,
    adapter: str | Path | None = None,
    format: str = "bundle",
    input_size: tuple[int, int] | None = None,
    opset: int = ONNX_OPSET,
) -> ExportResult:
    """Write the detector bundle ``out/`` (and ``out/detector.onnx`` with ``format="onnx"``); see the module doc."""
    if format not in EXPORT_FORMATS:
        raise ExportError(f"format must be one of {', '.join(EXPORT_FORMATS)}, got {format!r}")
    if format == "onnx":
        require_onnx()
        if input_size is None:
            raise ExportError("--format onnx needs --input_size [H, W], the camera's resolution (the graph fixes "
                              "height and width; the batch stays dynamic)")
    probe_file = load_probe(probe)
    weights_sha256 = backbone.weights_hash()
    check_provenance(probe_file, backbone, adapter, weights_sha256)
    pre = probe_file.record["preprocess"]
    if int(pre["size"]) != int(backbone.img_size):
        raise ExportError(f"{probe_file.source}: the probe's features are {pre['size']} px, backbone.img_size is "
                          f"{backbone.img_size}")
    network, adapter_entry = build_network(backbone, adapter, probe_file)
    preprocess = {"size": int(pre["size"]), "crop": int(pre["crop"]), "mean": IMAGENET_MEAN.tolist(),
                  "std": IMAGENET_STD.tolist()}
    recorded = probe_file.provenance
    provenance = {
        "backbone": backbone_record(backbone, weights_sha256),
        "adapter": recorded.get("adapter"),
        "hazard": recorded.get("hazard"),
        "probe": {"file": probe_file.source.name, "sha256": file_sha256(probe_file.source),
                  "method": probe_file.record.get("method"), "date": recorded.get("date"),
                  "gaft_version": recorded.get("gaft_version")},
        "gaft_version": __version__,
        "date": now(),
    }
    probe_entry = {"threshold": probe_file.threshold, "threshold_by": probe_file.record["threshold_by"],
                   "estimate": probe_file.record["estimate"], "method": probe_file.record.get("method")}
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    extra, files = {}, []
    onnx_path = out / ONNX_FILE
    if format == "onnx":
        module = DetectorModule(network, preprocess["size"], preprocess["crop"], preprocess["mean"], preprocess["std"])
        extra["onnx"] = export_onnx(module, onnx_path, input_size, opset)
    elif onnx_path.exists():
        onnx_path.unlink()  # a graph of an earlier export would not match this bundle
    write_bundle(out, network, name=backbone.name, adapter=adapter_entry, probe=probe_entry, preprocess=preprocess,
                 provenance=provenance, extra=extra)
    bundle = read_bundle(out)
    files = [out / "detector.safetensors", out / "detector.json"] + ([onnx_path] if format == "onnx" else [])
    return ExportResult(out=out, files=files, record=bundle.record)
