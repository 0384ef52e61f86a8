"""Export a detector bundle: backbone weights + adapter file + deployable probe in one artifact.

    gaft export --backbone.weights dinov2_vits14_pretrain.pth \\
        --adapter runs/gaft_qkv_mlp/version_0/checkpoints/best.adapter.safetensors \\
        --probe runs/deploy/probe --out runs/deploy/detector
    gaft export ... --format onnx --input_size [480,640]     # also detector.onnx for one camera resolution

``OUT/detector.safetensors`` + ``OUT/detector.json`` hold the backbone with LoRA merged into its weights
(VPT / AdaptFormer kept as modules), the probe, its threshold, the preprocessing (bottom-centre crop, area
resize, ImageNet normalisation) and the provenance; ``gaft.deploy.HazardDetector.load(OUT)`` runs it without
Lightning. The probe must have been fitted on the same backbone weights and adapter file (checked by
sha256; what differs is named). ``--format onnx`` adds ``OUT/detector.onnx``: uint8 RGB [B, H, W, 3] →
probability [B], heatmap [B, h, w], preprocessing inside the graph, batch dynamic (optional extra ``deploy``).
"""

from __future__ import annotations

from typing import Literal

HELP = "export backbone + adapter + deployable probe as one detector bundle (safetensors + JSON, optional ONNX)"


def add_arguments(parser) -> None:
    from gaft.backbone import BackboneConfig
    from gaft.pipelines.export import EXPORT_FORMATS, ONNX_OPSET

    parser.add_class_arguments(BackboneConfig, "backbone", help="the backbone the probe was fitted on")
    parser.add_argument("--adapter", type=str | None, default=None,
                        help="Stage 1 adapter file (.safetensors) the probe was fitted with (none: frozen backbone)")
    parser.add_argument("--probe", type=str, required=True, help="folder of 'gaft probe fit' (probe.safetensors)")
    parser.add_argument("--out", type=str, required=True, help="bundle folder to write")
    parser.add_argument("--format", type=Literal[EXPORT_FORMATS], default="bundle",
                        help="bundle (safetensors + JSON) or onnx (the bundle plus detector.onnx)")
    parser.add_argument("--input_size", type=tuple[int, int] | None, default=None,
                        help="[H, W] of the camera frames the ONNX graph takes (required with --format onnx)")
    parser.add_argument("--opset", type=int, default=ONNX_OPSET, help="ONNX opset")


def run(cfg) -> int:
    import sys

    from gaft.errors import UserError
    from gaft.pipelines.export import export_detector

    try:
        result = export_detector(cfg.out, cfg.backbone, cfg.probe, cfg.adapter, cfg.format, cfg.input_size,
                                 cfg.opset)
    except (UserError, OSError) as err:
        print(f"gaft export: {err}", file=sys.stderr)
        return 2
    record = result.record
    probe, adapter = record["probe"], record["adapter"]
    if adapter is None:
        how = "no adapter"
    else:
        spec = adapter["merged"] or adapter["kept"]
        how = f"{spec.get('name') or spec.get('class_path')} " + ("merged into the weights" if adapter["merged"]
                                                                  else "kept as modules")
    print(f"detector bundle: {record['backbone']['name']} ({how}), {probe['pooling']} pooling, threshold "
          f"{probe['threshold']:.6g} on the logit (probability {probe['probability_threshold']:.4g}), "
          f"{record['preprocess']['size']} px input")
    for file in result.files:
        print(f"  {file}")
    return 0
