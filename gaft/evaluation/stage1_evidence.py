"""Stage 1 evidence files: where they are and what they hold (docs/method.md §8, §11).

The one owner of these files (record, figure, writing, reading, finding). At the end of every Stage 1 fit,
:class:`gaft.modules.evidence.Stage1Evidence` computes the numbers and writes, through
:func:`write_evidence`, into the fit's log directory (beside ``checkpoints/``)::

    stage1_evidence.json   L_geo and corr(R, M*) with adapters off (frozen) and on (adapted), and L_KL, on
                           the held-out traversal sequences; per frame and as means
    stage1_evidence.png    fixed held-out frames: RGB | M* | R frozen | R adapted

This is what shows that geometry anchoring happened where Stage 2 cannot (a tiny random ViT, whose LOSO
F2 is near zero for every method). A report finds the file of an evaluation through the adapter it read
(``LOGDIR/checkpoints/best.adapter.safetensors`` → ``LOGDIR/stage1_evidence.json``) or, in a study's
layout, beside its run directory (``OUT/<entry>/run<seed>/loso`` → ``OUT/<entry>/run<seed>/stage1/``).
"""

from __future__ import annotations

import io
import json
import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from gaft.errors import UserError
from gaft.io import atomic_write

EVIDENCE_FILE = "stage1_evidence.json"
EVIDENCE_FIGURE = "stage1_evidence.png"
FORMAT = "gaft.stage1_evidence"
VERSION = 1
# the numbers of a report row: (section, key) of the JSON
NUMBERS = (("frozen", "loss_geo"), ("adapted", "loss_geo"), ("frozen", "corr"), ("adapted", "corr"),
           ("adapted", "loss_kl"))


class EvidenceFileError(UserError, ValueError):
    """A stage1_evidence.json that is not valid JSON or lacks what a report reads; the message names the file."""


def evidence_record(summary: dict[str, Any], per_frame: dict[str, list], figure_frames: list[str],
                    **facts: Any) -> dict[str, Any]:
    """The whole ``stage1_evidence.json``: format, means, ``facts`` (adapter, backbone, split ...), per frame."""
    return {"format": FORMAT, "version": VERSION, **summary, **facts, "figure_frames": list(figure_frames),
            "per_frame": per_frame}


def write_evidence(folder: str | Path, record: dict[str, Any], png: bytes | None) -> Path:
    """Write ``stage1_evidence.json`` (and the figure, if any) into ``folder`` atomically; returns the JSON's path."""
    folder = Path(folder)
    atomic_write(folder / EVIDENCE_FILE, json.dumps(record, indent=1, allow_nan=False) + "\n")
    if png is not None:
        atomic_write(folder / EVIDENCE_FIGURE, png)
    return folder / EVIDENCE_FILE


def evidence_figure(frames: list[dict[str, Any]], title: str = "") -> bytes | None:
    """PNG bytes: one row per figure frame, RGB | M* | R frozen | R adapted (viridis, 0 to 1); None without frames.

    Each frame holds ``frame_id``, ``rgb`` [S, S, 3], ``prior``, ``valid``, ``R_frozen``, ``R_adapted`` [S, S]
    and its per-frame numbers (:class:`gaft.modules.evidence.Evidence`).
    """
    if not frames:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = len(frames)
    fig, axes = plt.subplots(rows, 4, figsize=(10.4, 2.75 * rows + 0.5), squeeze=False, constrained_layout=True)
    grey = plt.get_cmap("viridis").with_extremes(bad="0.55")
    for row, frame in zip(axes, frames):
        invalid = frame["valid"] <= 0
        row[0].imshow(frame["rgb"])
        row[0].set_title(f"RGB  {frame['frame_id']}", fontsize=8)
        row[1].imshow(np.ma.masked_where(invalid, frame["prior"]), cmap=grey, vmin=0, vmax=1)
        row[1].set_title("M* (grey: no valid depth)", fontsize=8)
        for ax, name in ((row[2], "frozen"), (row[3], "adapted")):
            ax.imshow(frame[f"R_{name}"], cmap="viridis", vmin=0, vmax=1)
            ax.set_title(f"R {name}: r = {_text(frame[f'corr_{name}'], 2)}, "
                         f"L_geo = {_text(frame[f'loss_geo_{name}'], 3)}", fontsize=8)
        for ax in row:
            ax.set_xticks([])
            ax.set_yticks([])
    if title:
        fig.suptitle(title, fontsize=9)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=90)
    plt.close(fig)
    return buffer.getvalue()


def _text(value: float, digits: int) -> str:
    return f"{value:.{digits}f}" if math.isfinite(value) else "—"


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
