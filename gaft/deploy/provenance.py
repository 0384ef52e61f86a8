"""What the deployable probe and the detector bundle record about their origin: adapter identity and dates."""

from __future__ import annotations

import datetime
from pathlib import Path
from typing import Any

from gaft.adapters.io import read_adapter_record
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
