"""What the deployable probe and the detector bundle record about their origin: adapter identity and dates."""

from __future__ import annotations

import datetime
from pathlib import Path
from typing import Any

from gaft.adapters.io import json_path, read_adapter_record
from gaft.errors import UserError
from gaft.io import file_sha256


def now() -> str:
    """The current UTC time, ISO 8601 to the second."""
    return datetime.datetime.now(datetime.timezone.utc).replace(microsecond=0).isoformat()


def adapter_provenance(adapter_file: str | Path | None) -> dict[str, Any] | None:
    """What identifies an adapter file: its name, sha256, recorded config and parameter count (``None``: none)."""
    if adapter_file is None:
        return None
    record = read_adapter_record(adapter_file)
    return {"file": Path(adapter_file).name, "sha256": file_sha256(adapter_file), "spec": record["adapter"],
            "num_parameters": int(record.get("num_parameters") or 0)}


def require_adapter_json(adapter_file: str | Path | None, allowed: bool, error: type[UserError]) -> None:
    """Refuse an adapter file whose JSON record (``NAME.json``) is missing unless ``allowed`` (docs/method.md D9.14).

    The record says what the adapter was trained on; a ``.safetensors`` copied alone would otherwise be
    deployed on the strength of its header's copy without a word. ``gaft test/predict/validate`` refuse it
    the same way, with the same flag.
    """
    if adapter_file is None or allowed or not Path(adapter_file).is_file() or json_path(adapter_file).is_file():
        return
    raise error(f"{json_path(adapter_file)}: missing, the JSON record of the adapter file {adapter_file} (what it "
                "was trained on); copy it beside the .safetensors, or pass --allow_adapter_without_json true to "
                "trust the record in the file's header")
