"""The detector's ONNX graphs: one fixed camera size, position embeddings resampled once, fp32 or int8.

``gaft export --format onnx --input_size [H, W]`` writes ``detector.onnx``: uint8 RGB ``rgb [B, H, W, 3]``
→ ``probability [B]``, ``heatmap [B, h, w]``, ``logit [B]`` (batch dynamic, H and W fixed), the crop, the
area resize (a matrix product, :class:`gaft.deploy.network.DetectorModule`) and the normalisation inside.
The network input is always the backbone's ``img_size`` square, so the position embedding is the stored
one, resampled once when the weights were loaded for that size: the graph holds **no Resize** node (a
bicubic Resize of the position grid is a known failure of DINOv2 graphs in ONNX Runtime), and
:func:`export_graph` refuses a graph that has one.

Exporters (``exporter``): ``dynamo`` (``torch.onnx.export(dynamo=True)``, needs ``onnxscript``),
``torchscript`` (the tracer), or ``auto``: dynamo where it exports and checks, else the tracer; the
record says which one wrote the graph. ``--quantize int8`` adds ``detector.int8.onnx``: ONNX Runtime's
dynamic quantization of the MatMul and Gemm weights (int8, activations quantised per batch at run time),
which the export gate (:mod:`gaft.pipelines.export_gate`) must pass before it is kept.
"""

from __future__ import annotations

import logging
import warnings
from pathlib import Path
from typing import Any

import torch

from gaft.deploy.network import DetectorModule
from gaft.errors import UserError
from gaft.io import file_sha256

ONNX_OPSET = 17
ONNX_OUTPUTS = ("probability", "heatmap", "logit")
EXPORTERS = ("auto", "dynamo", "torchscript")
QUANTIZE = ("int8",)
QUANTIZED_OPS = ["MatMul", "Gemm"]


class ExportError(UserError, ValueError):
    """An export that cannot be made as asked (a probe for another backbone, no ONNX support, a failed gate...)."""


def require_onnx():
    """``onnx``, or an :class:`ExportError` naming the optional extra that provides it."""
    try:
        import onnx
        import onnxruntime  # noqa: F401  (the gate and the int8 quantizer run it)
    except ImportError as err:
        raise ExportError("--format onnx needs the optional extra 'deploy' (onnx, onnxruntime, onnxscript): "
                          "pip install -e '.[deploy]'") from err
    return onnx


def graph_ops(path: str | Path) -> set[str]:
    """Every operator type in the graph at ``path``, its subgraphs and local functions included."""
    onnx = require_onnx()
    model = onnx.load(str(path))
    ops, stack = set(), [model.graph, *[f for f in model.functions]]
    while stack:
        graph = stack.pop()
        for node in graph.node:
            ops.add(node.op_type)
            stack += [a.g for a in node.attribute if a.g is not None and a.g.node] + \
                [g for a in node.attribute for g in a.graphs]
    return ops


def _example(input_size: tuple[int, int]) -> torch.Tensor:
    # batch 2 while tracing, so no size-1 batch dimension is specialised into the graph
    return torch.randint(0, 256, (2, *input_size, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))


def _dynamo(module: DetectorModule, path: Path, example: torch.Tensor, opset: int) -> None:
    import onnxscript  # noqa: F401  (the dynamo exporter's dependency; ImportError → the fallback)

    batch = torch.export.Dim("batch", min=1, max=4096)
    program = torch.onnx.export(module, (example,), dynamo=True, opset_version=max(opset, 18),
                                input_names=["rgb"], output_names=list(ONNX_OUTPUTS),
                                dynamic_shapes={"rgb": {0: batch}}, optimize=True, verbose=False)
    program.save(str(path))


def _torchscript(module: DetectorModule, path: Path, example: torch.Tensor, opset: int) -> None:
    torch.onnx.export(module, (example,), str(path), dynamo=False, opset_version=opset,
                      input_names=["rgb"], output_names=list(ONNX_OUTPUTS),
                      dynamic_axes={name: {0: "batch"} for name in ("rgb", *ONNX_OUTPUTS)})


def export_graph(module: DetectorModule, path: str | Path, input_size: tuple[int, int], opset: int = ONNX_OPSET,
                 exporter: str = "auto") -> dict[str, Any]:
    """Write ``module`` (with its logit output) as an ONNX graph at ``path``; returns the graph's record."""
    onnx = require_onnx()
    if exporter not in EXPORTERS:
        raise ExportError(f"--exporter must be one of {', '.join(EXPORTERS)}, got {exporter!r}")
    height, width = (int(v) for v in input_size)
    if height < 1 or width < 1:
        raise ExportError(f"input_size must be positive [H, W], got {list(input_size)}")
    module, path, example = module.with_logit(), Path(path), _example((height, width))
    tries = {"auto": ("dynamo", "torchscript"), "dynamo": ("dynamo",), "torchscript": ("torchscript",)}[exporter]
    failures = []
    for name in tries:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # the exporters' deprecation and tracer notes
                (_dynamo if name == "dynamo" else _torchscript)(module.eval(), path, example, opset)
            onnx.checker.check_model(str(path))
            used = name
            break
        except Exception as err:  # noqa: BLE001  (any exporter failure: try the next one, report all)
            failures.append(f"{name}: {type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}")
            path.unlink(missing_ok=True)
    else:
        raise ExportError(f"no ONNX exporter could write the detector ({'; '.join(failures)})")
    if "Resize" in graph_ops(path):  # the position grid must have been resampled once, outside the graph
        path.unlink(missing_ok=True)
        raise ExportError("the ONNX graph resizes inside (a Resize node): the position embeddings were not "
                          "resampled for the fixed input size")
    model = onnx.load(str(path))
    return {"file": None, "input": "rgb: uint8 RGB [B, H, W, 3]", "input_size": [height, width],
            "outputs": {"probability": "[B] float32", "heatmap": "[B, h, w] float32", "logit": "[B] float32"},
            "dynamic": ["batch"], "opset": int(model.opset_import[0].version), "exporter": used,
            "exporter_fallback_reason": failures[0] if failures else None, "precision": "float32",
            "sha256": file_sha256(path), "bytes": path.stat().st_size}


def quantize_int8(source: str | Path, path: str | Path, fp32_record: dict[str, Any]) -> dict[str, Any]:
    """``source``'s graph with MatMul/Gemm weights in int8 (ONNX Runtime dynamic quantization) at ``path``."""
    require_onnx()
    from onnxruntime.quantization import QuantType, quantize_dynamic

    path = Path(path)
    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.ERROR)  # the quantizer's "consider pre-processing" note on the root logger
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            quantize_dynamic(str(source), str(path), op_types_to_quantize=QUANTIZED_OPS,
                             weight_type=QuantType.QInt8)
    finally:
        root.setLevel(level)
    return {**fp32_record, "precision": "int8 weights (MatMul, Gemm; dynamic activation quantization)",
            "quantized_ops": list(QUANTIZED_OPS), "sha256": file_sha256(path), "bytes": path.stat().st_size}
