"""The detector bundle: one artifact with the model, its preprocessing, its threshold and where it came from.

``gaft export`` writes a directory ``DETECTOR/``::

    DETECTOR/detector.safetensors   tensors (float32):
                                      backbone.<name>   the ViT's state dict: LoRA merged into the weights
                                                        (peft's merge_and_unload), VPT prompts
                                                        (backbone.prompt_provider.prompts) and AdaptFormer
                                                        branches (backbone.blocks.N.mlp.{base_layer,down,up}.*)
                                                        kept as modules
                                      probe.weight [D]  folded probe weights, probe.bias [1]
                                    header metadata "gaft": the JSON below, so the file alone is a bundle
    DETECTOR/detector.json          {"format": "gaft-detector", "version": 1,
                                     "backbone": {"name", "architecture": {img_size, patch_size, embed_dim, depth,
                                                  num_heads, mlp_ratio, eps, num_register_tokens,
                                                  pos_embed_interpolation, pos_embed_antialias}},
                                     "adapter": {"kept": {"name", "init_args"} | null,   # rebuilt by the loader
                                                 "merged": {"name", "init_args"} | null, # LoRA, in the weights
                                                 "file", "sha256", "num_parameters"} | null,
                                     "probe": {"pooling", "dim", "logit": "h · weight + bias",
                                               "threshold" (on the logit), "probability_threshold" (σ of it),
                                               "alarm": "logit >= threshold", "threshold_by", "estimate",
                                               "threshold_rule": {"rule", "scores", "target", "measured",
                                                                  "warning"?}},
                                     "preprocess": {"input": "uint8 RGB [H, W, 3]", "size", "crop",
                                                    "crop_rule", "resize": "area", "mean", "std"},
                                     "outputs": {"probability": [B], "heatmap": [B, h, w], "logit": [B],
                                                 "grid": [h, w]},
                                     "provenance": {backbone (name, weights, weights_sha256, architecture),
                                                    adapter, hazard set, probe file sha256, gaft version,
                                                    dates},
                                     "onnx": {"file": "detector.onnx", "sha256", "input_size": [H, W], "opset",
                                              "exporter", ...},                          # optional
                                     "onnx_int8": {... "file": "detector.int8.onnx"},    # optional
                                     "check": {the export gate's comparison}}            # optional
    DETECTOR/detector.onnx          with ``--format onnx``: uint8 [B, H, W, 3] → probability [B], heatmap [B, h, w],
                                    logit [B]
    DETECTOR/detector.int8.onnx     with ``--quantize int8``: the same graph, MatMul/Gemm weights in int8

Every field of the record is validated by :data:`gaft.deploy.schema.DETECTOR_SCHEMA` (located messages).
:func:`read_bundle` takes the directory or the ``.safetensors`` file, compares ``detector.json`` with the
header record and every graph file with the sha256 its record holds; :func:`build_network` rebuilds the
model from the record without the training code (the ViT, the kept adapter's modules, the probe) and
refuses tensors that do not fit the recorded architecture, other tensors and non-finite values, naming
the keys. :func:`write_bundle` writes the record last: the old records go first, then the graphs, the
weights (whose header is a record) and ``detector.json``, so a process killed at any point leaves either no
bundle or one whose records describe the files beside them.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save as save_safetensors_bytes

from gaft.backbone import VisionTransformer
from gaft.deploy.network import DetectorNetwork
from gaft.deploy.schema import DETECTOR_SCHEMA, architecture_problem, check_finite_tensors, validate
from gaft.errors import UserError
from gaft.io import atomic_write, file_sha256
from gaft.records import differences, format_problem

FORMAT = "gaft-detector"
VERSION = 1
WEIGHTS_FILE = "detector.safetensors"
RECORD_FILE = "detector.json"
ONNX_FILE = "detector.onnx"
INT8_FILE = "detector.int8.onnx"
PROBE_TENSORS = ("probe.weight", "probe.bias")
GRAPH_KEYS = {"onnx": ONNX_FILE, "onnx_int8": INT8_FILE}  # record key → the graph file it describes
METADATA_KEY = "gaft"
BACKBONE_PREFIX = "backbone."
CROP_RULE = "bottom-centre square of side min(crop, H, W) at x0 = (W - side) // 2, y0 = H - side"


class BundleError(UserError, ValueError):
    """A bundle that cannot be read or does not fit what it says it holds; the message names file and keys."""


def architecture_of(backbone: VisionTransformer) -> dict[str, Any]:
    """The constructor arguments that rebuild ``backbone``'s shapes (LayerScale values come with the weights)."""
    block = backbone.blocks[0]
    fc1 = next(m for n, m in block.named_modules() if n.endswith("fc1"))  # also inside a kept AdaptFormer branch
    # the weights' stored position grid (37×37 in the release), resampled to the bundle's grid; recorded only
    # where it is not the working grid, so a random backbone's record is the one written before
    stored = tuple(getattr(backbone, "pos_embed_grid", backbone.grid_size))
    grid = {} if stored == tuple(backbone.grid_size) else {"pos_embed_grid": list(stored)}
    return {
        **grid,
        "img_size": int(backbone.img_size),
        "patch_size": int(backbone.patch_size),
        "embed_dim": int(backbone.embed_dim),
        "depth": int(backbone.depth),
        "num_heads": int(backbone.num_heads),
        "mlp_ratio": fc1.out_features / backbone.embed_dim,
        "eps": float(block.norm1.eps),
        "num_register_tokens": int(backbone.num_register_tokens),
        "pos_embed_interpolation": backbone.pos_embed_interpolation,
        "pos_embed_antialias": bool(backbone.pos_embed_antialias),
    }


def probability_threshold(threshold: float) -> float:
    """σ(threshold): the probability at the logit threshold (alarms stay defined on the logit)."""
    return 1.0 / (1.0 + math.exp(-threshold)) if threshold >= 0 else math.exp(threshold) / (1.0 + math.exp(threshold))


@dataclass
class Bundle:
    """A read bundle: its record (detector.json), its tensors and where it was read from."""

    record: dict[str, Any]
    tensors: dict[str, torch.Tensor]
    source: Path

    @property
    def directory(self) -> Path:
        return self.source.parent

    @property
    def threshold(self) -> float:
        return float(self.record["probe"]["threshold"])

    def graph(self, key: str = "onnx") -> Path | None:
        """The graph file recorded under ``key`` (``onnx``, ``onnx_int8``), or ``None`` when none was exported."""
        entry = self.record.get(key)
        return self.directory / entry["file"] if entry else None


def describe_threshold_rule(rule: Mapping[str, Any] | None) -> str:
    """One line: the threshold rule, its target and what the held-out rows measured (``gaft probe fit``, ``detect``)."""
    if not rule:
        return "threshold rule: not recorded (a probe fitted before rules were recorded)"
    target, m = rule.get("target", {}), rule.get("measured", {})

    def value(key: str) -> str:
        return "n/a" if m.get(key) is None else format(m[key], ".3g")

    goal = (f"at most {target['false_alarms_per_1k']:g} false alarms per 1k frames" if "false_alarms_per_1k" in target
            else f"F{target.get('beta', 2):g}-optimal")
    return (f"threshold rule {rule.get('rule')} ({goal}, alarm {target.get('alarm', '1/1')}, on {rule.get('scores')}):"
            f" measured {value('false_alarms_per_1k')} false alarms per 1k normal frames, event recall "
            f"{value('event_recall')} of {m.get('events')} events, mean lead {value('mean_lead_frames')} frames, "
            f"{value('normal_alarm_rate')} of normal frames above the threshold")


def write_bundle(
    directory: str | os.PathLike,
    network: DetectorNetwork,
    *,
    name: str,
    adapter: Mapping[str, Any] | None,
    probe: Mapping[str, Any],
    preprocess: Mapping[str, Any],
    provenance: Mapping[str, Any],
    extra: Mapping[str, Any] | None = None,
    staged: Mapping[str, Path] | None = None,
) -> Path:
    """Write ``DIRECTORY/detector.safetensors`` and ``detector.json`` (see :func:`commit_bundle`); returns the folder.

    Args:
        network: the detector; its backbone holds merged LoRA weights and any kept adapter modules.
        name: the backbone preset name (recorded).
        adapter: ``{"kept": spec | None, "merged": spec | None, "file", "sha256", "num_parameters"}`` or ``None``.
        probe: ``threshold``, ``threshold_by``, ``estimate``, ``threshold_rule`` (the rest is filled in).
        preprocess: ``size``, ``crop``, ``mean``, ``std``.
        provenance: what the bundle was made from.
        extra: further top-level entries (``onnx``, ``onnx_int8``: the graphs; ``check``: the export gate).
        staged: graph file name → a finished temporary file in ``directory`` that becomes it.
    """
    record = bundle_record(network, name=name, adapter=adapter, probe=probe, preprocess=preprocess,
                           provenance=provenance, extra=extra)
    return commit_bundle(directory, record, bundle_tensors(network), staged)


def bundle_record(network: DetectorNetwork, *, name: str, adapter: Mapping[str, Any] | None,
                  probe: Mapping[str, Any], preprocess: Mapping[str, Any], provenance: Mapping[str, Any],
                  extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """``detector.json`` of ``network`` (validated by the schema; a non-finite threshold is refused here)."""
    threshold = float(probe["threshold"])
    record = {
        "format": FORMAT,
        "version": VERSION,
        "backbone": {"name": name, "architecture": architecture_of(network.backbone)},
        "adapter": dict(adapter) if adapter else None,
        "probe": {
            "pooling": network.pooling,
            "dim": int(network.probe_weight.shape[0]),
            "logit": "h · weight + bias (standardisation folded in; h = the pooled feature, docs/method.md §9.1)",
            "threshold": threshold,
            "probability_threshold": probability_threshold(threshold) if math.isfinite(threshold) else threshold,
            "alarm": "logit >= threshold",
            **{k: v for k, v in probe.items() if k not in ("pooling", "threshold")},
        },
        "preprocess": {
            "input": "uint8 RGB [H, W, 3]",
            "size": int(preprocess["size"]),
            "crop": int(preprocess["crop"]),
            "crop_rule": CROP_RULE,
            "resize": "area (cv2.INTER_AREA), rounded to uint8",
            "mean": [float(v) for v in preprocess["mean"]],
            "std": [float(v) for v in preprocess["std"]],
        },
        "outputs": {"probability": "[B] float32", "heatmap": "[B, h, w] float32 in [0, 1] (CLS rollout, min-max)",
                    "logit": "[B] float32 (the probe's score; alarm when logit >= threshold)",
                    "grid": list(network.grid)},
        "provenance": dict(provenance),
        **dict(extra or {}),
    }
    record = json.loads(json.dumps(record, default=str))  # what a reader will see
    return validate(record, DETECTOR_SCHEMA, RECORD_FILE, BundleError)


def bundle_tensors(network: DetectorNetwork) -> dict[str, torch.Tensor]:
    """The bundle's tensors: ``backbone.*`` and the folded probe (refused when any holds NaN or inf)."""
    tensors = {BACKBONE_PREFIX + k: v.detach().cpu().float().contiguous()
               for k, v in network.backbone.state_dict().items()}
    tensors["probe.weight"] = network.probe_weight.detach().cpu().contiguous()
    tensors["probe.bias"] = network.probe_bias.detach().cpu().contiguous()
    check_finite_tensors(tensors, "the exported model", BundleError)
    return tensors


def commit_bundle(directory: str | os.PathLike, record: Mapping[str, Any], tensors: Mapping[str, torch.Tensor],
                  staged: Mapping[str, Path] | None = None) -> Path:
    """Replace the bundle in ``directory``: old records out first, then the graphs, the weights, the record last.

    A kill before the end leaves no record (``read_bundle`` says there is no bundle) or, after the weights,
    the weights file whose header record describes the graphs already in place; never a record beside
    files it does not describe. Graph files of an earlier export that this one does not write are removed.
    """
    directory = Path(directory)
    text = json.dumps(record, indent=2, default=str)
    payload = save_safetensors_bytes(dict(tensors), metadata={METADATA_KEY: text})
    directory.mkdir(parents=True, exist_ok=True)
    for old in (RECORD_FILE, WEIGHTS_FILE):
        (directory / old).unlink(missing_ok=True)
    staged = dict(staged or {})
    for file in GRAPH_KEYS.values():
        if file in staged:
            Path(staged[file]).replace(directory / file)
        else:
            (directory / file).unlink(missing_ok=True)  # a graph of an earlier export would not match
    atomic_write(directory / WEIGHTS_FILE, payload)
    atomic_write(directory / RECORD_FILE, text + "\n")
    return directory


def _weights_path(path: Path) -> Path:
    if path.is_dir():
        return path / WEIGHTS_FILE
    if path.suffix == ".json":
        return path.with_suffix(".safetensors")
    return path


def read_bundle(path: str | os.PathLike) -> Bundle:
    """Read a bundle (the ``DETECTOR`` directory or its ``detector.safetensors``); checks format and version."""
    weights = _weights_path(Path(path))
    if not weights.is_file():
        raise BundleError(f"{path}: no detector bundle here (expected {weights}; write one with 'gaft export')")
    try:
        with safe_open(str(weights), framework="pt", device="cpu") as handle:  # memory-mapped
            metadata = handle.metadata() or {}
            tensors = {key: handle.get_tensor(key) for key in handle.keys()}
    except (SafetensorError, OSError, ValueError) as err:
        raise BundleError(f"{weights}: not a readable safetensors file ({err})") from err
    try:
        record, source = json.loads(metadata.get(METADATA_KEY, "null")), weights
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise BundleError(f"the record in the header of {weights} is not valid JSON ({err})") from err
    side = weights.with_name(RECORD_FILE) if weights.name == WEIGHTS_FILE else weights.with_suffix(".json")
    if side.is_file():
        try:
            written = json.loads(side.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError, OSError) as err:
            raise BundleError(f"{side} is not a readable JSON record ({err})") from err
        if record is None:
            record, source = written, side
        elif written != record:  # the header travels with the tensors: an edited JSON would describe other ones
            lines = differences(record, written, "{key}: {recorded} in the safetensors header, {requested} in "
                                                 f"{side.name}")
            raise BundleError(f"{side} differs from the record in {weights.name}; rewrite the bundle with 'gaft "
                              "export' instead of editing it. Differing:\n  " + "\n  ".join(lines))
    problem = format_problem(record, source, "detector", FORMAT, VERSION, ())
    if problem:
        raise BundleError(problem)
    validate(record, DETECTOR_SCHEMA, source, BundleError)
    problem = architecture_problem(record["backbone"]["architecture"])
    expected = probability_threshold(record["probe"]["threshold"])
    if problem is None and abs(record["probe"]["probability_threshold"] - expected) > 1e-6:
        problem = (f"key 'probe.probability_threshold': {record['probe']['probability_threshold']!r} is not "
                   f"σ(probe.threshold) = {expected!r}")
    if problem:
        raise BundleError(f"{source}: {problem}")
    bundle = Bundle(record=record, tensors=tensors, source=weights)
    if weights.name == WEIGHTS_FILE:  # a bundle folder: its graphs are part of it (a lone .safetensors is not)
        _check_graphs(bundle)
    return bundle


def _check_graphs(bundle: Bundle) -> None:
    """Every graph the record names exists beside it with the recorded sha256 (else replaced or damaged)."""
    for key, file in GRAPH_KEYS.items():
        path = bundle.graph(key)
        if path is None:
            continue
        if path.name != file:
            raise BundleError(f"{bundle.source}: key '{key}.file' is {path.name!r}, a bundle's graph is {file!r}")
        if not path.is_file():
            raise BundleError(f"{path}: missing, although the bundle's record describes it; re-export with "
                              "'gaft export'")
        try:
            digest = file_sha256(path)
        except OSError as err:
            raise BundleError(f"{path}: cannot be read ({err})") from err
        if digest != bundle.record[key]["sha256"]:
            raise BundleError(f"{path}: sha256 {digest[:12]}… differs from the {bundle.record[key]['sha256'][:12]}… "
                              f"recorded in {RECORD_FILE} (replaced or damaged after the export); re-export with "
                              "'gaft export'")


def _mismatch(bundle: Bundle, own: Mapping[str, torch.Tensor], given: Mapping[str, torch.Tensor]) -> list[str]:
    missing, unexpected = sorted(set(own) - set(given)), sorted(set(given) - set(own))
    lines = [f"{k}: {list(given[k].shape)} in the bundle, {list(own[k].shape)} for the recorded architecture"
             for k in sorted(set(own) & set(given)) if tuple(given[k].shape) != tuple(own[k].shape)]
    if missing:
        lines.append(f"missing in the bundle: {', '.join(missing[:8])}{' ...' if len(missing) > 8 else ''}")
    if unexpected:
        lines.append(f"not in the recorded model: {', '.join(unexpected[:8])}{' ...' if len(unexpected) > 8 else ''}")
    return lines


def build_network(bundle: Bundle, device: str | torch.device = "cpu") -> DetectorNetwork:
    """The :class:`DetectorNetwork` of a bundle, on ``device``, in eval mode with every parameter frozen."""
    record = bundle.record
    arch = record["backbone"].get("architecture")
    if not isinstance(arch, Mapping):
        raise BundleError(f"{bundle.source}: key 'backbone.architecture' is missing")
    try:
        # built on the CPU and then given the bundle's tensors (assign): a meta-device build would be free of
        # memory but its random initialisation goes through torch's reference kernels, whose first use
        # imports the compiler stack (seconds at every load; a CPU initialisation of ViT-S takes ~0.3 s)
        backbone = VisionTransformer(**arch)
    except TypeError as err:
        raise BundleError(f"{bundle.source}: backbone.architecture does not describe a gaft ViT ({err})") from err
    kept = (record.get("adapter") or {}).get("kept")
    if kept:
        from gaft.adapters import ADAPTERS

        try:
            ADAPTERS.build(kept).inject(backbone)
        except (KeyError, TypeError, ValueError) as err:
            raise BundleError(f"{bundle.source}: key 'adapter.kept' does not build an adapter ({err})") from err
    given = {k[len(BACKBONE_PREFIX):]: v for k, v in bundle.tensors.items() if k.startswith(BACKBONE_PREFIX)}
    own = backbone.state_dict()
    problems = _mismatch(bundle, own, given)
    weight, bias = bundle.tensors.get("probe.weight"), bundle.tensors.get("probe.bias")
    others = sorted(k for k in bundle.tensors if not k.startswith(BACKBONE_PREFIX) and k not in PROBE_TENSORS)
    if others:
        problems.append(f"not in a detector bundle: {', '.join(others[:8])}")
    if weight is None or bias is None:
        problems.append("missing in the bundle: probe.weight, probe.bias")
    else:
        if tuple(weight.shape) != (arch.get("embed_dim"),):
            problems.append(f"probe.weight: {list(weight.shape)} in the bundle, [{arch.get('embed_dim')}] for the "
                            "recorded architecture")
        if tuple(bias.shape) != (1,):
            problems.append(f"probe.bias: {list(bias.shape)} in the bundle, [1] expected")
    if problems:
        raise BundleError(f"{bundle.source}: the tensors do not fit the recorded backbone "
                          f"{record['backbone'].get('name')!r} ({_describe(arch, kept)}):\n  " + "\n  ".join(problems))
    check_finite_tensors(bundle.tensors, bundle.source, BundleError)
    backbone.load_state_dict(given, strict=True, assign=True)
    # a bundle works at one size (preprocess.size): its network refuses another grid, naming the size to
    # resize to, instead of resampling the position grid silently; HazardDetector resizes every frame first
    backbone.fix_grid(backbone.grid_size)
    network = DetectorNetwork(backbone, weight, bias, record["probe"].get("pooling", "rollout"))
    network.requires_grad_(False)
    return network.to(device).eval()


def _describe(arch: Mapping[str, Any], kept: Mapping[str, Any] | None) -> str:
    sizes = ", ".join(f"{k} {arch.get(k)}" for k in ("embed_dim", "depth", "num_heads", "img_size"))
    return sizes + (f", adapter {kept.get('name') or kept.get('class_path')}" if kept else "")
