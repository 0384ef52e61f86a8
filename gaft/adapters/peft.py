"""gaft LoRA adapters ⇄ Hugging Face ``peft`` LoRA folders on ``transformers``' ``Dinov2Model`` (docs/method.md §7).

:func:`export_peft` writes ``adapter_config.json`` and ``adapter_model.safetensors`` in the module names of
``Dinov2Model``, so that ``peft.PeftModel.from_pretrained(Dinov2Model.from_pretrained(...), DIR)`` computes
the features gaft computes with the adapter (the same backbone weights assumed: the record's weights, or
``facebook/dinov2-*`` for the release). gaft's fused ``attn.qkv`` is three linear layers there; its update
``s·B A`` ([3D, D]) splits exactly into three LoRAs of the same rank that share ``A``:
``B_q = B[:D]``, ``B_k = B[D:2D]``, ``B_v = B[2D:]``. peft's scale is ``lora_alpha / r``, so
``lora_alpha = s·r`` (s = α for ``alpha_mode: absolute``, α / r for ``ratio``).

Two namings exist: transformers ≥ 5 names the attention ``q_proj``, ``k_proj``, ``v_proj``, ``o_proj``;
earlier versions (and the released checkpoints) ``attention.attention.query|key|value`` and
``attention.output.dense``. ``naming="auto"`` takes the installed transformers' (the earlier names when it is
not installed). The MLP is ``mlp.fc1`` / ``mlp.fc2`` in both.

:func:`import_peft` goes the other way for LoRA folders in either naming: query/key/value LoRAs become one
LoRA on ``attn.qkv`` — of the same rank when they share ``A`` (an exported gaft adapter), else of the summed
ranks with a block-diagonal ``B`` (exact, whichever of the three are present); per-module scales are folded
into ``B`` and smaller ranks padded with zeros, so the imported adapter computes what peft computes.
Adapters with no peft form (VPT's prompt tokens, AdaptFormer's parallel bottleneck) are refused, as are
peft options gaft's LoRA does not have (DoRA, trained biases, rank or alpha patterns, fan_in_fan_out).
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any, Literal

import torch
from safetensors.torch import load_file
from safetensors.torch import save as save_safetensors_bytes

from gaft.errors import UserError
from gaft.io import atomic_write, write_json

CONFIG_NAME = "adapter_config.json"
WEIGHTS_NAME = "adapter_model.safetensors"
RECORD_NAME = "gaft_adapter.json"  # the gaft record of the exported adapter (peft ignores it)
PREFIX = "base_model.model."
HF_BASES = {"dinov2_vits14": "facebook/dinov2-small", "dinov2_vitb14": "facebook/dinov2-base",
            "dinov2_vitl14": "facebook/dinov2-large", "dinov2_vits14_reg": "facebook/dinov2-with-registers-small",
            "dinov2_vitb14_reg": "facebook/dinov2-with-registers-base",
            "dinov2_vitl14_reg": "facebook/dinov2-with-registers-large"}
NAMINGS = {  # gaft module (per block) → Dinov2Model module(s) (per layer); qkv gives three
    "proj": {"attn.qkv": ("attention.q_proj", "attention.k_proj", "attention.v_proj"),
             "attn.proj": ("attention.o_proj",), "mlp.fc1": ("mlp.fc1",), "mlp.fc2": ("mlp.fc2",)},
    "query": {"attn.qkv": ("attention.attention.query", "attention.attention.key", "attention.attention.value"),
              "attn.proj": ("attention.output.dense",), "mlp.fc1": ("mlp.fc1",), "mlp.fc2": ("mlp.fc2",)},
}
_GAFT_KEY = re.compile(r"^blocks\.(\d+)\.(attn\.qkv|attn\.proj|mlp\.fc1|mlp\.fc2)\.lora_([AB])$")
_PEFT_KEY = re.compile(r"^(?:base_model\.model\.)?encoder\.layer\.(\d+)\.(.+)\.lora_([AB])(?:\.default)?\.weight$")


class PeftInteropError(UserError, ValueError):
    """An adapter that has no peft form, or a peft folder gaft's LoRA cannot represent (the message says which)."""


def installed_naming() -> str:
    """``proj`` for transformers ≥ 5, ``query`` for earlier versions or without transformers."""
    try:
        import transformers
    except ImportError:
        return "query"
    return "proj" if int(transformers.__version__.split(".")[0]) >= 5 else "query"


def lora_settings(record: dict[str, Any], path: Path) -> tuple[int, float]:
    """(r, scale) of a gaft adapter record; refuses adapters that are not LoRA."""
    from gaft.adapters import ADAPTERS
    from gaft.adapters.lora import LoRAAdapter, lora_scaling

    spec = record["adapter"]
    adapter = ADAPTERS.build(spec)
    name = spec.get("name") or spec.get("class_path")
    if not isinstance(adapter, LoRAAdapter):
        raise PeftInteropError(f"{path}: adapter {name!r} has no peft form: peft's LoRA adds low-rank updates to "
                               "linear layers, and this adapter is no such update (VPT adds prompt tokens, "
                               "AdaptFormer a parallel bottleneck MLP); only LoRA adapters (lora_qkv, "
                               "lora_qkv_mlp) can be exported")
    args = spec.get("init_args") or {}
    return adapter.r, lora_scaling(args.get("alpha", 0.5), adapter.r, args.get("alpha_mode", "absolute"))


def export_peft(adapter_path: str | Path, out: str | Path,
                naming: Literal["auto", "proj", "query"] = "auto") -> Path:
    """Write the peft folder of a gaft LoRA adapter file (see the module docstring); returns the folder."""
    from gaft.adapters.io import read_adapter_record

    path, out = Path(adapter_path), Path(out)
    record = read_adapter_record(path)
    r, scale = lora_settings(record, path)
    names = NAMINGS[installed_naming() if naming == "auto" else naming]
    tensors, targets = {}, []
    for key, value in sorted(load_file(str(path)).items()):
        match = _GAFT_KEY.match(key)
        if match is None:
            raise PeftInteropError(f"{path}: tensor {key!r} is no LoRA of a block's qkv, proj, fc1 or fc2")
        block, module, part = match.groups()
        hf_modules = names[module]
        pieces = value.chunk(len(hf_modules), dim=0) if part == "B" else [value] * len(hf_modules)  # B [3D, r]
        for hf, piece in zip(hf_modules, pieces):
            target = f"encoder.layer.{block}.{hf}"
            tensors[f"{PREFIX}{target}.lora_{part}.weight"] = piece.contiguous().clone()
            if target not in targets:
                targets.append(target)
    backbone = record["backbone"]
    config = {
        "peft_type": "LORA", "task_type": None, "auto_mapping": None,
        "base_model_name_or_path": HF_BASES.get(backbone.get("name"), backbone.get("weights")),
        "revision": None, "inference_mode": True, "r": r, "lora_alpha": scale * r, "lora_dropout": 0.0,
        "target_modules": sorted(targets, key=_natural), "bias": "none", "fan_in_fan_out": False,
        "use_rslora": False, "use_dora": False, "modules_to_save": None, "init_lora_weights": True,
        "layers_to_transform": None, "layers_pattern": None, "rank_pattern": {}, "alpha_pattern": {},
    }
    out.mkdir(parents=True, exist_ok=True)
    atomic_write(out / WEIGHTS_NAME, save_safetensors_bytes(tensors, metadata={"format": "pt"}))
    write_json(out / RECORD_NAME, {"exported_from": str(path), "naming": naming, **record})
    write_json(out / CONFIG_NAME, config)  # last: a folder with a config is a complete one
    return out


def _natural(text: str) -> list:
    return [int(p) if p.isdigit() else p for p in re.split(r"(\d+)", text)]


def _read_peft(folder: Path) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    config_path, weights_path = folder / CONFIG_NAME, folder / WEIGHTS_NAME
    for file in (config_path, weights_path):
        if not file.is_file():
            raise PeftInteropError(f"{file}: not found; a peft LoRA folder holds {CONFIG_NAME} and {WEIGHTS_NAME}")
    try:
        config = json.loads(config_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise PeftInteropError(f"{config_path}: not valid JSON: {exc}") from exc
    if not isinstance(config, dict) or config.get("peft_type") != "LORA":
        kind = config.get("peft_type") if isinstance(config, dict) else config
        raise PeftInteropError(f"{config_path}: peft_type {kind!r}; only LoRA folders can be imported")
    unsupported = [(key, config.get(key)) for key in ("use_dora", "fan_in_fan_out", "modules_to_save",
                                                      "rank_pattern", "alpha_pattern") if config.get(key)]
    if config.get("bias", "none") != "none":
        unsupported.append(("bias", config["bias"]))
    if unsupported:
        listing = ", ".join(f"{k} = {v!r}" for k, v in unsupported)
        raise PeftInteropError(f"{config_path}: {listing}: gaft's LoRA has no such option (expected the defaults)")
    for key in ("r", "lora_alpha"):
        if not isinstance(config.get(key), int | float) or not config[key] > 0:
            raise PeftInteropError(f"{config_path}: {key} must be a positive number, got {config.get(key)!r}")
    return config, load_file(str(weights_path))


def _peft_parts(config: dict, tensors: dict[str, torch.Tensor], source: Path) -> dict[tuple[int, str], dict]:
    """{(block, gaft module): {slot: (A, B·scale)}} of a peft folder (slot 0-2 of qkv, 0 otherwise)."""
    to_gaft = {hf: (module, slot) for names in NAMINGS.values() for module, hfs in names.items()
               for slot, hf in enumerate(hfs)}
    scale = config["lora_alpha"] / (math.sqrt(config["r"]) if config.get("use_rslora") else config["r"])
    pairs: dict[tuple[int, str], dict[str, torch.Tensor]] = {}
    for key, value in tensors.items():
        match = _PEFT_KEY.match(key)
        if match is None or match.group(2) not in to_gaft:
            raise PeftInteropError(f"{source / WEIGHTS_NAME}: tensor {key!r} is no LoRA of a Dinov2Model layer's "
                                   f"query/key/value, output projection, fc1 or fc2")
        block, hf, part = match.groups()
        pairs.setdefault((int(block), hf), {})[part] = value.float()
    parts: dict[tuple[int, str], dict] = {}
    for (block, hf), ab in pairs.items():
        if set(ab) != {"A", "B"}:
            raise PeftInteropError(f"{source / WEIGHTS_NAME}: layer {block} {hf} has lora_{''.join(ab)} only")
        module, slot = to_gaft[hf]
        parts.setdefault((block, module), {})[slot] = (ab["A"], ab["B"] * scale)
    return parts


def _fuse(slots: dict[int, tuple[torch.Tensor, torch.Tensor]], count: int, out_features: int) -> tuple:
    """One (A [r, in], B [out, r]) whose B A equals the slots' updates stacked along the output."""
    part = out_features // count
    if len(slots) == count and all(torch.equal(slots[0][0], slots[i][0]) for i in range(count)):
        return slots[0][0], torch.cat([slots[i][1] for i in range(count)], dim=0)  # a shared A: the same rank
    a = torch.cat([slots[i][0] for i in sorted(slots)], dim=0)
    b = torch.zeros(out_features, a.shape[0])
    col = 0
    for i in sorted(slots):
        rank = slots[i][0].shape[0]
        b[i * part:(i + 1) * part, col:col + rank] = slots[i][1]
        col += rank
    return a, b


def import_peft(folder: str | Path, out: str | Path, backbone) -> Path:
    """A gaft adapter file (``out``, .safetensors + .json) from a peft LoRA folder, on ``backbone`` (BackboneConfig)."""
    from gaft.adapters import ADAPTERS
    from gaft.adapters.io import save_adapter

    folder = Path(folder)
    config, tensors = _read_peft(folder)
    parts = _peft_parts(config, tensors, folder)
    targets = sorted({module for _, module in parts}, key=list(NAMINGS["proj"]).index)
    model = backbone.build()
    fused = {}
    for (block, module), slots in parts.items():
        linear = model.get_submodule(f"blocks.{block}.{module}")
        fused[f"blocks.{block}.{module}"] = _fuse(slots, 3 if module == "attn.qkv" else 1, linear.out_features)
    rank = max(a.shape[0] for a, _ in fused.values())
    name = "lora_qkv" if targets == ["attn.qkv"] else "lora_qkv_mlp"
    adapter = ADAPTERS.build({"name": name, "init_args": {"r": rank, "alpha": 1.0, "alpha_mode": "absolute",
                                                          "targets": targets}}).inject(model)
    state = {key: torch.zeros_like(value) for key, value in adapter.state_dict().items()}  # absent layers: no update
    for path, (a, b) in fused.items():
        state[f"{path}.lora_A"][: a.shape[0]] = a
        state[f"{path}.lora_B"][:, : b.shape[1]] = b
    adapter.load_state_dict(state)
    origin = {"imported_from_peft": str(folder), "peft_r": config["r"], "peft_lora_alpha": config["lora_alpha"],
              "peft_target_modules": config.get("target_modules")}
    return save_adapter(out, adapter, backbone, training=origin)
