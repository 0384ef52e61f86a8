"""Adapter files: the trained adapter alone, as Stage 2 loads it.

``NAME.safetensors`` holds the adapter parameters (keys relative to the backbone, as in
:meth:`Adapter.state_dict`); ``NAME.json`` beside it says how to rebuild it and what it was trained on::

    {"format": "gaft-adapter", "version": 1,
     "adapter": {"name": "lora_qkv_mlp", "init_args": {...}},        # or "class_path" for a plugin class
     "num_parameters": 2064384,
     "backbone": {"name": "dinov2_vits14", "weights": "dinov2_vits14_pretrain.pth", "weights_sha256": "...",
                  "architecture": {"patch_size": 14, "embed_dim": 384, "depth": 12, "num_heads": 6, "img_size": 224}},
     "training": {...}}                                                 # free-form: step, epoch, val loss

The same JSON is stored in the safetensors header (metadata key ``gaft``), so a file that travels
alone still loads; when both are there they must agree (an edited ``x.json`` would otherwise rebuild
another adapter than the one trained, e.g. with another ``alpha``). Both files are written atomically.
:func:`load_adapter` refuses a file whose backbone or adapter config differs from what the caller asks
for, and says which keys differ.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from safetensors import SafetensorError
from safetensors.torch import load as load_safetensors_bytes
from safetensors.torch import save as save_safetensors_bytes

from gaft.adapters.base import Adapter
from gaft.adapters.registry import ADAPTERS
from gaft.backbone import BackboneConfig, BackboneIdentity
from gaft.errors import UserError
from gaft.io import atomic_write
from gaft.records import differences

FORMAT = "gaft-adapter"
VERSION = 1
METADATA_KEY = "gaft"


class AdapterMismatchError(UserError, ValueError):
    """An adapter file does not fit the backbone or adapter config it is loaded into."""


def json_path(path: str | os.PathLike) -> Path:
    """The JSON record beside an adapter file (``x.safetensors`` → ``x.json``)."""
    return Path(path).with_suffix(".json")


def backbone_record(config: BackboneConfig, weights_sha256: str | None = None) -> dict[str, Any]:
    """What identifies a backbone: preset, weights file, sha256 of its values, resolved architecture
    (:meth:`gaft.backbone.BackboneIdentity.record`, the one owner of that record)."""
    return BackboneIdentity.of(config, weights_sha256).record()


def save_adapter(
    path: str | os.PathLike,
    adapter: Adapter,
    backbone: BackboneConfig,
    *,
    weights_sha256: str | None = None,
    training: Mapping[str, Any] | None = None,
) -> Path:
    """Write ``path`` (.safetensors) and its JSON record; returns the safetensors path.

    Args:
        adapter: an injected adapter (its parameters are what is saved).
        backbone: the config of the backbone it is injected in.
        weights_sha256: the backbone's hash when already known (hashing a weights file reads it whole).
        training: free-form facts recorded under ``"training"`` (step, epoch, losses).
    """
    path = Path(path)
    if path.suffix != ".safetensors":
        raise ValueError(f"adapter file {path} must end with .safetensors")
    path.parent.mkdir(parents=True, exist_ok=True)
    record = {
        "format": FORMAT,
        "version": VERSION,
        "adapter": adapter.config(),
        "num_parameters": adapter.num_parameters(),
        "backbone": backbone_record(backbone, weights_sha256),
        "training": dict(training or {}),
    }
    text = json.dumps(record, indent=2, default=str)
    tensors = {name: value.detach().cpu().contiguous() for name, value in adapter.state_dict().items()}
    atomic_write(path, save_safetensors_bytes(tensors, metadata={METADATA_KEY: text}))
    atomic_write(json_path(path), (text + "\n").encode())
    return path


def _read(path: Path) -> tuple[dict, dict]:
    if not path.is_file():
        raise FileNotFoundError(f"adapter file {path} does not exist")
    data = path.read_bytes()
    try:
        tensors = load_safetensors_bytes(data)
    except (SafetensorError, ValueError) as exc:
        raise AdapterMismatchError(f"adapter file {path} is not a readable safetensors file: {exc}") from exc
    side = json_path(path)
    try:
        header_len = int.from_bytes(data[:8], "little")
        header = json.loads(data[8 : 8 + header_len])
        embedded = json.loads((header.get("__metadata__") or {}).get(METADATA_KEY, "null"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise AdapterMismatchError(f"adapter record in the header of {path} is not valid JSON: {exc}") from exc
    record, source = embedded, path
    if side.is_file():
        try:
            record, source = json.loads(side.read_text()), side
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise AdapterMismatchError(f"adapter record {side} is not valid JSON: {exc}") from exc
        if embedded is not None and record != embedded:
            lines = differences(embedded, record, "{key}: {recorded} in the safetensors header, {requested} in "
                                                  f"{side.name}")
            raise AdapterMismatchError(
                f"{side} and the record in the header of {path} disagree; the header is what was saved with the "
                "parameters, so restore the JSON file (or delete it: the header alone suffices):\n  "
                + "\n  ".join(lines or ["(the same keys, values of other types)"]))
    if not isinstance(record, dict) or record.get("format") != FORMAT:
        raise AdapterMismatchError(f"{source} is not a gaft adapter record (expected \"format\": \"{FORMAT}\"; "
                                   f"write adapter files with gaft.adapters.io.save_adapter)")
    if record.get("version") != VERSION:
        raise AdapterMismatchError(f"{source}: adapter record version {record.get('version')!r}, this gaft reads "
                                   f"version {VERSION}")
    for key in ("adapter", "backbone"):
        if not isinstance(record.get(key), dict):
            raise AdapterMismatchError(f"{source}: key {key!r} is missing or not an object")
    return record, tensors


def read_adapter_record(path: str | os.PathLike) -> dict[str, Any]:
    """The JSON record of an adapter file (from ``x.json``, else from the safetensors header)."""
    return _read(Path(path))[0]


def _differences(saved: Mapping, wanted: Mapping) -> list[str]:
    return differences(saved, wanted, "{key}: {recorded} in the file, {requested} here")


def _adapter_spec(adapter: Adapter | Mapping[str, Any]) -> dict[str, Any]:
    """The one spec form (:meth:`Adapter.config`) of an adapter or of a spec by name or class path."""
    if isinstance(adapter, Adapter):
        return adapter.config()
    return ADAPTERS.build(dict(adapter)).config()  # a registry name and its class path compare equal


def check_adapter_record(record: Mapping[str, Any], backbone: BackboneConfig,
                         adapter: Adapter | Mapping[str, Any] | None = None, *, source: str = "adapter file",
                         weights_sha256: str | None = None, check_weights: bool = True) -> None:
    """Raise :class:`AdapterMismatchError` naming every key where ``record`` differs from what is asked for."""
    problems = []
    wanted_backbone = backbone_record(backbone, weights_sha256 if check_weights else "<unchecked>")
    saved_backbone = dict(record["backbone"])
    if not check_weights:
        saved_backbone["weights_sha256"] = "<unchecked>"
    saved_backbone.pop("weights", None)  # a file name is a hint; the hash is the identity
    wanted_backbone.pop("weights")
    problems += [f"backbone.{line}" for line in _differences(saved_backbone, wanted_backbone)]
    if adapter is not None:
        saved, wanted = _adapter_spec(record["adapter"]), _adapter_spec(adapter)
        problems += [f"adapter.{line}" for line in _differences(saved, wanted)]
    if problems:
        trained_on = record["backbone"].get("weights") or "random init"
        raise AdapterMismatchError(
            f"{source} does not fit (trained on backbone {record['backbone'].get('name')!r} with weights "
            f"{trained_on}); what differs:\n  " + "\n  ".join(problems)
        )


def load_adapter(
    path: str | os.PathLike,
    backbone: BackboneConfig,
    adapter: Adapter | Mapping[str, Any] | None = None,
    *,
    device: str | None = None,
    check_weights: bool = True,
) -> Adapter:
    """Build ``backbone``, inject the adapter recorded in ``path`` and load its parameters.

    Args:
        path: the ``.safetensors`` file written by :func:`save_adapter`.
        backbone: the backbone to load into; its preset, architecture and weights hash must match the record.
        adapter: optional adapter config the caller expects (an :class:`Adapter` or a spec
            ``{"name" | "class_path": ..., "init_args": {...}}``); when given it must match the record.
        check_weights: compare the sha256 of the backbone's weights (turn off only to study a transfer on purpose).

    Returns:
        The injected adapter; ``adapter.backbone`` is the backbone with the trained adapter in place.
    """
    path = Path(path)
    record, tensors = _read(path)
    check_adapter_record(record, backbone, adapter, source=f"adapter file {path}", check_weights=check_weights)
    built = ADAPTERS.build(record["adapter"])
    model = built.inject(backbone.build(device=device))
    own = dict(built.named_parameters())
    missing, unexpected = sorted(set(own) - set(tensors)), sorted(set(tensors) - set(own))
    shapes = [f"{key}: {list(tensors[key].shape)} in the file, {list(own[key].shape)} here"
              for key in sorted(set(own) & set(tensors)) if tensors[key].shape != own[key].shape]
    if missing or unexpected or shapes:
        lines = ([f"missing in the file: {', '.join(missing[:6])}{' ...' if len(missing) > 6 else ''}"] if missing
                 else []) + ([f"not in the adapter: {', '.join(unexpected[:6])}"
                              f"{' ...' if len(unexpected) > 6 else ''}"] if unexpected else []) + shapes
        raise AdapterMismatchError(f"adapter file {path}: parameters do not fit "
                                   f"{record['adapter'].get('name') or record['adapter'].get('class_path')} on "
                                   f"{backbone.name}:\n  " + "\n  ".join(lines))
    built.load_state_dict(tensors)
    del model
    return built
