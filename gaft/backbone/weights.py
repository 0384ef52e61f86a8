"""Backbone weight files: reading, format detection and conversion to gaft's names (docs/method.md §5).

Key mapping lives in one pure function, :func:`convert_state_dict` (timm's ``checkpoint_filter_fn``
idea). Accepted layouts:

- ``dinov2``: the original release (``dinov2_vits14_pretrain.pth``, ``dinov2_vits14_reg4_pretrain.pth``):
  gaft's own names (``register_tokens [1, R, D]`` in register models);
- ``timm``: ``vit_small_patch14_dinov2``: the same names without ``mask_token``; register models
  (``vit_small_patch14_reg4_dinov2``) hold ``reg_token`` and, being ``no_embed_class``, a position
  embedding without the CLS entry (timm folded it into ``cls_token``);
- ``hf``: Hugging Face ``Dinov2Model`` / ``Dinov2WithRegistersModel`` (``embeddings.*``,
  ``encoder.layer.N.*``, ``layernorm.*``, with an optional ``dinov2.`` / ``dinov2_with_registers.``
  prefix), with either attention naming: ``attention.attention.{query,key,value}`` +
  ``attention.output.dense`` (released checkpoints, transformers < 5) or ``attention.{q,k,v}_proj`` +
  ``attention.o_proj`` (transformers 5).

Each layout's own code resizes the 37×37 position grid its own way; :func:`pos_embed_rule` names that
way, and the backbone keeps the stored grid and resamples it per input size by that rule
(:mod:`gaft.backbone.pos_embed`). A name instead of a path is resolved by :mod:`gaft.backbone.resolve`.

Files: ``.pth``/``.pt``/``.bin`` (``torch.load(weights_only=True)``, ``state_dict``/``model`` wrappers
unwrapped), ``.safetensors``, or a Hugging Face directory (``config.json`` + ``model.safetensors`` or
``pytorch_model.bin``). A ``config.json`` beside the weights supplies the LayerNorm epsilon.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import Tensor, nn

from gaft.backbone.pos_embed import resize_pos_embed, square_grid
from gaft.errors import UserError

FORMATS = ("dinov2", "timm", "hf")

# (layout, has registers) → (interpolation, antialias): how that layout's own code resizes the grid
_POS_EMBED_RULES: dict[tuple[str, bool], tuple[str, bool]] = {
    # torch hub dinov2_vit*14: interpolate_offset=0.1, interpolate_antialias=False
    ("dinov2", False): ("release", False),
    # torch hub dinov2_vit*14_reg: interpolate_offset=0.0 (interpolate by size), interpolate_antialias=True
    ("dinov2", True): ("size", True),
    # timm resample_abs_pos_embed (load time and dynamic_img_size): bicubic by size, antialias=True
    ("timm", False): ("size", True),
    ("timm", True): ("size", True),
    # transformers Dinov2Embeddings / Dinov2WithRegistersEmbeddings.interpolate_pos_encoding
    ("hf", False): ("size", False),
    ("hf", True): ("size", True),
}
# where each layout keeps its register tokens [1, R, D] (after prefix stripping)
_REGISTER_KEYS = ("register_tokens", "reg_token", "embeddings.register_tokens")


class WeightsFormatError(UserError, ValueError):
    """A weights file whose layout or shapes do not fit the backbone."""


@dataclass
class WeightsFile:
    """A weights file as read from disk: raw state dict plus hints from a ``config.json``."""

    path: Path
    state_dict: dict[str, Tensor]
    eps: float | None = None
    config: dict = field(default_factory=dict)


# Hugging Face → gaft, per key after the ``dinov2.`` prefix is stripped
_HF_RENAMES: list[tuple[re.Pattern, str]] = [
    (re.compile(r"^embeddings\.cls_token$"), "cls_token"),
    (re.compile(r"^embeddings\.mask_token$"), "mask_token"),
    (re.compile(r"^embeddings\.register_tokens$"), "register_tokens"),
    (re.compile(r"^embeddings\.position_embeddings$"), "pos_embed"),
    (re.compile(r"^embeddings\.patch_embeddings\.projection\.(weight|bias)$"), r"patch_embed.proj.\1"),
    (re.compile(r"^encoder\.layer\.(\d+)\.norm([12])\.(weight|bias)$"), r"blocks.\1.norm\2.\3"),
    (re.compile(r"^encoder\.layer\.(\d+)\.attention\.output\.dense\.(weight|bias)$"), r"blocks.\1.attn.proj.\2"),
    (re.compile(r"^encoder\.layer\.(\d+)\.attention\.o_proj\.(weight|bias)$"), r"blocks.\1.attn.proj.\2"),
    (re.compile(r"^encoder\.layer\.(\d+)\.layer_scale([12])\.lambda1$"), r"blocks.\1.ls\2.gamma"),
    (re.compile(r"^encoder\.layer\.(\d+)\.mlp\.(fc[12])\.(weight|bias)$"), r"blocks.\1.mlp.\2.\3"),
    (re.compile(r"^layernorm\.(weight|bias)$"), r"norm.\1"),
]
# both attention namings; q, k, v are stacked in this order into the fused qkv
_HF_QKV = re.compile(
    r"^encoder\.layer\.(\d+)\.attention\.(?:attention\.(query|key|value)|(q|k|v)_proj)\.(weight|bias)$"
)
_QKV_INDEX = {"query": 0, "key": 1, "value": 2, "q": 0, "k": 1, "v": 2}


def detect_format(state_dict: Mapping[str, Tensor]) -> str | None:
    """``"dinov2"``, ``"timm"``, ``"hf"`` or ``None`` when the layout is not recognised."""
    keys = set(_strip_prefixes(state_dict))
    if "embeddings.patch_embeddings.projection.weight" in keys:
        return "hf"
    if "patch_embed.proj.weight" in keys:
        if "reg_token" in keys:
            return "timm"
        return "dinov2" if "mask_token" in keys or "register_tokens" in keys else "timm"
    return None


def count_register_tokens(state_dict: Mapping[str, Tensor]) -> int:
    """Register tokens a state dict of any accepted layout carries (0 for the plain models)."""
    sd = _strip_prefixes(state_dict)
    return next((int(sd[key].shape[1]) for key in _REGISTER_KEYS if key in sd and sd[key].ndim == 3), 0)


def pos_embed_rule(state_dict: Mapping[str, Tensor]) -> tuple[str, bool]:
    """``(interpolation, antialias)`` the layout's own code resizes its position grid with.

    The release's plain models use its offset rule (``release``); its register models, timm and
    transformers interpolate by size. An unrecognised layout gets ``("size", False)``.
    """
    key = (detect_format(state_dict), count_register_tokens(state_dict) > 0)
    return _POS_EMBED_RULES.get(key, ("size", False))


def stored_pos_grid(state_dict: Mapping[str, Tensor]) -> tuple[int, int] | None:
    """The square position grid a state dict of any accepted layout stores (37×37 in the release), or None."""
    sd = _strip_prefixes(state_dict)
    pos = next((sd[k] for k in ("pos_embed", "embeddings.position_embeddings") if k in sd), None)
    if pos is None or pos.ndim != 3:
        return None
    # timm's no_embed_class register models store no CLS entry: 1 + h*w is never a square
    return square_grid(pos.shape[1]) or square_grid(pos.shape[1] - 1)


def _strip_prefixes(state_dict: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """Drop a ``module.`` (DataParallel) prefix; keep only the backbone's keys under a Hugging Face model
    prefix (``dinov2.``, ``dinov2_with_registers.``) when present (heads dropped)."""
    out = dict(state_dict)
    if out and all(k.startswith("module.") for k in out):
        out = {k[len("module.") :]: v for k, v in out.items()}
    for prefix in ("dinov2.", "dinov2_with_registers."):
        if any(k.startswith(prefix) for k in out):
            out = {k[len(prefix) :]: v for k, v in out.items() if k.startswith(prefix)}
            break
    return out


def convert_state_dict(
    state_dict: Mapping[str, Tensor],
    grid_size: tuple[int, int] | None = None,
    *,
    interpolation: str | None = None,
    antialias: bool | None = None,
) -> dict[str, Tensor]:
    """Convert a foreign backbone state dict to gaft's names; the one place key mapping lives.

    Args:
        state_dict: any accepted layout (see the module docstring).
        grid_size: patch grid to resize the position embedding to (bicubic, CLS kept); ``None`` keeps
            the stored grid.
        interpolation, antialias: the resize rule (see :func:`resize_pos_embed`); ``None`` takes the
            layout's own (:func:`pos_embed_rule`).

    Returns:
        A state dict with gaft's keys. An unrecognised layout is returned unchanged, so that the
        caller's key check names what is missing and unexpected.
    """
    fmt = detect_format(state_dict)
    default_interpolation, default_antialias = pos_embed_rule(state_dict)
    sd = _strip_prefixes(state_dict)
    if fmt == "hf":
        sd = _convert_hf(sd)
    elif fmt == "timm":
        sd = _convert_timm(sd)
    if grid_size is not None and "pos_embed" in sd:
        sd["pos_embed"] = resize_pos_embed(
            sd["pos_embed"],
            grid_size,
            interpolation=default_interpolation if interpolation is None else interpolation,
            antialias=default_antialias if antialias is None else antialias,
        )
    return sd


def _convert_timm(sd: dict[str, Tensor]) -> dict[str, Tensor]:
    out = dict(sd)
    if "reg_token" in out:
        out["register_tokens"] = out.pop("reg_token")
    pos = out.get("pos_embed")
    if pos is not None and pos.ndim == 3 and math.isqrt(pos.shape[1]) ** 2 == pos.shape[1]:
        # no_embed_class (the register models): timm added the CLS entry to cls_token, so a zero entry
        # gives the same sum (1 + h*w is never a square, so a square count means no CLS entry)
        out["pos_embed"] = torch.cat([pos.new_zeros(1, 1, pos.shape[2]), pos], dim=1)
    return out


def _convert_hf(sd: dict[str, Tensor]) -> dict[str, Tensor]:
    out: dict[str, Tensor] = {}
    qkv: dict[tuple[str, str], dict[int, Tensor]] = {}  # (block, weight|bias) → {0: q, 1: k, 2: v}
    for key, value in sd.items():
        match = _HF_QKV.match(key)
        if match:
            block, long_name, short_name, kind = match.groups()
            qkv.setdefault((block, kind), {})[_QKV_INDEX[long_name or short_name]] = value
            continue
        for pattern, target in _HF_RENAMES:
            if pattern.match(key):
                out[pattern.sub(target, key)] = value
                break
        else:
            out[key] = value  # left as is: reported as unexpected by the caller
    for (block, kind), parts in qkv.items():
        if sorted(parts) != [0, 1, 2]:
            names = {0: "query", 1: "key", 2: "value"}
            missing = [names[i] for i in range(3) if i not in parts]
            raise WeightsFormatError(f"Hugging Face layer {block}: attention {kind} lacks {', '.join(missing)}")
        out[f"blocks.{block}.attn.qkv.{kind}"] = torch.cat([parts[0], parts[1], parts[2]], dim=0)
    if "mask_token" in out and out["mask_token"].ndim == 3:  # [1, 1, D] in older releases
        out["mask_token"] = out["mask_token"].reshape(1, -1)
    return out


# reading --------------------------------------------------------------------------------------
def read_weights(path: str | Path) -> WeightsFile:
    """Read a weights file or Hugging Face directory into a raw state dict (no renaming)."""
    weights_path = resolve_weights_path(path)
    path = Path(path).expanduser()
    config_path = path / "config.json" if path.is_dir() else path.parent / "config.json"
    state_dict = _read_state_dict(weights_path)
    config: dict = {}
    if config_path.is_file():
        try:
            config = json.loads(config_path.read_text())
        except json.JSONDecodeError as exc:
            raise WeightsFormatError(f"{config_path}: not valid JSON ({exc})") from exc
    # a config.json beside a release .pth may belong to something else: trust it for HF layouts only
    hf = isinstance(config, dict) and detect_format(state_dict) == "hf"
    eps = config.get("layer_norm_eps") if hf else None
    return WeightsFile(weights_path, state_dict, None if eps is None else float(eps), config)


def resolve_weights_path(path: str | Path) -> Path:
    """The file that holds the tensors for ``path``: the file itself, or the one in a Hugging Face directory."""
    path = Path(path).expanduser()
    if not path.exists():
        raise FileNotFoundError(f"backbone weights not found: {path}")
    if path.is_dir():
        for name in ("model.safetensors", "pytorch_model.bin"):
            if (path / name).is_file():
                return path / name
        raise FileNotFoundError(
            f"backbone weights directory {path} holds neither model.safetensors nor pytorch_model.bin"
        )
    return path


def _read_state_dict(path: Path) -> dict[str, Tensor]:
    suffix = path.suffix.lower()
    if suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path))
    if suffix in (".pth", ".pt", ".bin", ".ckpt"):
        try:
            obj = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:
            raise WeightsFormatError(f"{path}: cannot read as a torch state dict ({exc})") from exc
        while isinstance(obj, Mapping):
            inner = next((obj[k] for k in ("state_dict", "model") if isinstance(obj.get(k), Mapping)), None)
            if inner is None:
                break
            obj = inner
        if not isinstance(obj, Mapping):
            raise WeightsFormatError(f"{path}: expected a state dict (mapping of tensors), got {type(obj).__name__}")
        return {k: v for k, v in obj.items() if isinstance(v, Tensor)}
    raise WeightsFormatError(
        f"{path}: unknown weights file type {suffix!r}; expected .pth, .pt, .bin, .safetensors or a "
        "Hugging Face directory"
    )


def load_weights(model: nn.Module, weights: WeightsFile) -> str:
    """Convert ``weights`` and load them into ``model``; every parameter must be covered.

    ``mask_token`` may be absent (timm). A position grid other than the model's stored one
    (``pos_embed_grid``; build the model with the file's, :func:`stored_pos_grid`, to keep it) is resized
    with the model's ``pos_embed_interpolation`` / ``pos_embed_antialias`` when it has them, else with the
    layout's own rule. Returns the detected format. Raises :class:`WeightsFormatError` naming the first missing and
    unexpected keys, a register count that differs from the model's, or a shape mismatch.
    """
    fmt = detect_format(weights.state_dict)
    registers, wanted = count_register_tokens(weights.state_dict), getattr(model, "num_register_tokens", 0)
    if registers != wanted:
        raise WeightsFormatError(
            f"{weights.path}: the weights carry {registers} register tokens, the backbone has {wanted}; pick a "
            f"preset {'with' if registers else 'without'} registers (dinov2_vits14{'_reg' if registers else ''}, ...)"
        )
    sd = convert_state_dict(
        weights.state_dict,
        grid_size=getattr(model, "pos_embed_grid", None) or getattr(model, "grid_size", None),
        interpolation=getattr(model, "pos_embed_interpolation", None),
        antialias=getattr(model, "pos_embed_antialias", None),
    )
    own = model.state_dict()
    missing = [k for k in own if k not in sd and k != "mask_token"]
    unexpected = [k for k in sd if k not in own]
    if missing or unexpected:
        layout = fmt or "unrecognised"
        raise WeightsFormatError(
            f"{weights.path}: layout {layout} does not fit the backbone; expected one of {', '.join(FORMATS)}. "
            f"Missing keys ({len(missing)}): {_first(missing)}; unexpected keys ({len(unexpected)}): "
            f"{_first(unexpected)}"
        )
    for key, value in sd.items():
        if value.shape != own[key].shape:
            raise WeightsFormatError(
                f"{weights.path}: {key} has shape {list(value.shape)}, the backbone expects "
                f"{list(own[key].shape)} (is the backbone preset the right size for these weights?)"
            )
    model.load_state_dict(sd, strict=False)
    return fmt or "unrecognised"


def _first(keys: list[str], count: int = 5) -> str:
    if not keys:
        return "none"
    shown = ", ".join(keys[:count])
    return shown + (f", ... ({len(keys) - count} more)" if len(keys) > count else "")
