"""Stage 1 evidence files: where they are and what they hold (docs/method.md §8, §11).

At the end of every Stage 1 fit, :class:`gaft.modules.callbacks.Stage1Evidence` writes into the fit's log
directory (beside ``checkpoints/``)::

    stage1_evidence.json   L_geo and corr(R, M*) with adapters off (frozen) and on (adapted), and L_KL, on
                           the held-out traversal sequences; per frame and as means
    stage1_evidence.png    fixed held-out frames: RGB | M* | R frozen | R adapted

This is what shows that geometry anchoring happened where Stage 2 cannot (a tiny random ViT, whose LOSO
F2 is near zero for every method). A report finds the file of an evaluation through the adapter it read
(``LOGDIR/checkpoints/best.adapter.safetensors`` → ``LOGDIR/stage1_evidence.json``) or, in a study's
layout, beside its run directory (``OUT/<entry>/run<seed>/loso`` → ``OUT/<entry>/run<seed>/stage1/``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from gaft.errors import UserError

EVIDENCE_FILE = "stage1_evidence.json"
EVIDENCE_FIGURE = "stage1_evidence.png"
FORMAT = "gaft.stage1_evidence"
VERSION = 1
# the numbers of a report row: (section, key) of the JSON
NUMBERS = (("frozen", "loss_geo"), ("adapted", "loss_geo"), ("frozen", "corr"), ("adapted", "corr"),
           ("adapted", "loss_kl"))


class EvidenceFileError(UserError, ValueError):
    """A stage1_evidence.json that is not valid JSON or lacks what a report reads; the message names the file."""


def read_evidence(path: str | Path) -> dict[str, Any]:
    """Read and check a ``stage1_evidence.json``; ``path`` may be the file or the folder holding it."""
    file = Path(path)
    if file.is_dir():
        file = file / EVIDENCE_FILE
    try:
        record = json.loads(file.read_text())
    except OSError as err:
        raise EvidenceFileError(f"{file}: cannot be read ({err.strerror or err})") from err
    except json.JSONDecodeError as err:
        raise EvidenceFileError(f"{file}: not valid JSON (line {err.lineno}: {err.msg})") from err
    if not isinstance(record, dict) or record.get("format") != FORMAT:
        raise EvidenceFileError(f"{file}: not a Stage 1 evidence file (expected \"format\": \"{FORMAT}\")")
    if record.get("version") != VERSION:
        raise EvidenceFileError(f"{file}: evidence version {record.get('version')!r}, this gaft reads {VERSION}")
    for section, key in NUMBERS:
        value = (record.get(section) or {}).get(key, "missing")
        if value is not None and not (isinstance(value, int | float) and math.isfinite(value)):
            raise EvidenceFileError(f"{file}: key {section}.{key} must be a finite number or null, got {value!r}")
    return record


def log_dir_of_adapter(adapter_file: str | Path) -> Path:
    """``LOGDIR/checkpoints/best.adapter.safetensors`` → ``LOGDIR``."""
    return Path(adapter_file).parent.parent


def evidence_of_run(run_dir: str | Path, adapter_file: str | Path | None) -> Path | None:
    """The evidence file of the Stage 1 run an evaluation's adapter came from, or None.

    Looked for beside the adapter's checkpoint folder first, then in ``../stage1/`` of the run directory
    (a study's layout; the first file found below it).
    """
    candidates = []
    if adapter_file:
        candidates.append(log_dir_of_adapter(adapter_file) / EVIDENCE_FILE)
    stage1 = Path(run_dir).parent / "stage1"
    for file in candidates:
        if file.is_file():
            return file
    if stage1.is_dir():
        found = sorted(stage1.rglob(EVIDENCE_FILE))
        if found:
            return found[0]
    return None


def find_evidence(paths: Iterable[str | Path]) -> list[Path]:
    """Every evidence file at or below ``paths`` (Stage 1 folders given to a report), sorted."""
    found: set[Path] = set()
    for raw in paths:
        path = Path(raw)
        if path.is_file() and path.name == EVIDENCE_FILE:
            found.add(path.resolve())
        elif path.is_dir():
            found.update(p.resolve() for p in path.rglob(EVIDENCE_FILE))
    return sorted(found)
