"""Export a detector bundle: backbone weights + adapter file + deployable probe in one artifact.

    gaft export --backbone.weights dinov2_vits14_pretrain.pth \\
        --adapter runs/gaft_qkv_mlp/version_0/checkpoints/best.adapter.safetensors \\
        --probe runs/deploy/probe --out runs/deploy/detector
    gaft export ... --format onnx --input_size [480,640]     # also detector.onnx for one camera resolution
    gaft export ... --format onnx --input_size [480,640] --check HAZARD_DIR --quantize int8   # gated int8 graph

``OUT/detector.safetensors`` + ``OUT/detector.json`` hold the backbone with LoRA merged into its weights
(VPT / AdaptFormer kept as modules), the probe, its threshold, the preprocessing (bottom-centre crop, area
resize, ImageNet normalisation) and the provenance; ``gaft.deploy.HazardDetector.load(OUT)`` runs it without
Lightning. The probe must have been fitted on the same backbone weights and adapter file (checked by
sha256; what differs is named). ``--format onnx`` adds ``OUT/detector.onnx``: uint8 RGB [B, H, W, 3] →
probability [B], heatmap [B, h, w], logit [B], preprocessing inside the graph, batch dynamic, no Resize node
(optional extra ``deploy``; ``--exporter auto`` tries the dynamo exporter, then the TorchScript one).
``--check HAZARD_DIR`` runs the eager model, the bundle and every graph on a hazard set and compares max
|Δlogit|, frame decisions, event recall, mean lead and false alarms per 1k under ``--alarm k/n``; the
comparison goes into the bundle's provenance and a form outside ``--budget`` fails the export with
nothing written. ``--quantize int8`` adds ``OUT/detector.int8.onnx`` (ONNX Runtime dynamic quantization of
MatMul/Gemm), only through the gate.
"""

from __future__ import annotations

from typing import Literal

HELP = "export backbone + adapter + deployable probe as one detector bundle (safetensors + JSON, optional ONNX)"


def add_arguments(parser) -> None:
    from gaft.backbone import BackboneConfig
    from gaft.pipelines.export import EXPORT_FORMATS
    from gaft.pipelines.export_gate import GateBudget
    from gaft.pipelines.onnx_export import EXPORTERS, ONNX_OPSET, QUANTIZE

    parser.add_class_arguments(BackboneConfig, "backbone", help="the backbone the probe was fitted on")
    parser.add_argument("--adapter", type=str | None, default=None,
                        help="Stage 1 adapter file (.safetensors) the probe was fitted with (none: frozen backbone)")
    parser.add_argument("--probe", type=str, required=True, help="folder of 'gaft probe fit' (probe.safetensors)")
    parser.add_argument("--out", type=str, required=True, help="bundle folder to write")
    parser.add_argument("--format", type=Literal[EXPORT_FORMATS], default="bundle",
                        help="bundle (safetensors + JSON) or onnx (the bundle plus detector.onnx)")
    parser.add_argument("--input_size", type=tuple[int, int] | None, default=None,
                        help="[H, W] of the camera frames the ONNX graph takes (required with --format onnx)")
    parser.add_argument("--opset", type=int, default=ONNX_OPSET, help="ONNX opset (the dynamo exporter writes >= 18)")
    parser.add_argument("--exporter", type=Literal[EXPORTERS], default="auto",
                        help="ONNX exporter: auto (dynamo where it works, else torchscript), dynamo, torchscript")
    parser.add_argument("--quantize", type=Literal[QUANTIZE] | None, default=None,
                        help="int8: also detector.int8.onnx (MatMul/Gemm weights in int8); needs --check")
    parser.add_argument("--check", type=str | None, default=None,
                        help="hazard set folder: the export gate compares eager, bundle and graphs on it")
    parser.add_argument("--alarm", type=str, default="1/1", help="temporal alarm rule k/n of the gate's event metrics")
    parser.add_argument("--budget", type=GateBudget, default=GateBudget(),
                        help="how far an exported form may stray from the eager model (--budget.max_logit_delta ...)")
    parser.add_argument("--allow_adapter_without_json", type=bool, default=False,
                        help="export an adapter file whose JSON record (NAME.json) is missing, trusting the record "
                             "in its safetensors header")


def run(cfg) -> int:
    import sys

    from gaft.errors import UserError
    from gaft.evaluation.events import AlarmRuleError, parse_alarm
    from gaft.pipelines.export import export_detector
    from gaft.pipelines.export_gate import GateBudget

    budget = cfg.budget if isinstance(cfg.budget, GateBudget) else GateBudget(**dict(cfg.budget))
    try:
        parse_alarm(cfg.alarm)
        result = export_detector(cfg.out, cfg.backbone, cfg.probe, cfg.adapter, cfg.format, cfg.input_size,
                                 cfg.opset, quantize=cfg.quantize, check=cfg.check, alarm=cfg.alarm, budget=budget,
                                 exporter=cfg.exporter, allow_adapter_without_json=cfg.allow_adapter_without_json)
    except (UserError, AlarmRuleError, OSError) as err:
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
    if result.check is not None:
        report, eager = result.check, result.check["eager"]

        def g(value) -> str:
            return "n/a" if value is None else f"{value:.3g}"

        print(f"export gate on {report['set']} ({report['frames']} frames, alarm {report['alarm']}): passed; eager "
              f"model: event recall {g(eager['event_recall'])}, mean lead {g(eager['mean_lead_frames'])} frames, "
              f"{g(eager['false_alarms_per_1k'])} false alarms per 1k")
        for name, form in report["forms"].items():
            print(f"  {name}: max |Δlogit| {g(form['max_abs_logit_delta'])}, {form['decision_changes']} decisions "
                  f"differ, event recall {g(form['event_recall'])}, mean lead {g(form['mean_lead_frames'])}, "
                  f"{g(form['false_alarms_per_1k'])} false alarms per 1k")
    return 0
