"""The report's Stage 1 evidence (docs/method.md §8, §11): per Stage 1 run, did R move onto M*?

For every Stage 1 run behind the evaluations (found through each evaluation's adapter or, in a study, beside
its run directory; :func:`gaft.evaluation.stage1_evidence.evidence_of_run`) and every evidence file below
the report's paths (Stage 1 folders given to ``gaft report``), one row: on the held-out traversal
sequences, L_geo and corr(R, M*) with adapters off (frozen) and on (adapted), and L_KL. The figures
(RGB | M* | R frozen | R adapted) are copied into ``OUT/stage1/`` so that report.md embeds them.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from gaft.evaluation.evaluations import NO_RUN, Evaluations
from gaft.evaluation.report.cells import markdown_table, num
from gaft.evaluation.stage1_evidence import EvidenceFileError, evidence_of_run, find_evidence, read_evidence

STAGE1_COLUMNS = (
    "entry", "evaluations", "run", "backbone", "adapter_weights", "frames", "frames_geo", "loss_geo_frozen",
    "loss_geo_adapted", "corr_frozen", "corr_adapted", "loss_kl", "figure", "path",
)  # fmt: skip
FIGURES = "stage1"  # folder of the copied figures inside the report's output


@dataclass
class Stage1Run:
    """One Stage 1 run's evidence file, its record and the evaluation entries that use its adapter."""

    path: Path
    record: dict[str, Any]
    labels: list[str] = field(default_factory=list)
    run: int | None = None

    @property
    def entry(self) -> str:
        """The entries that use it (", "-joined), or its log folder when no evaluation does."""
        return ", ".join(self.labels) if self.labels else "/".join(self.path.parent.parts[-3:])


def stage1_runs(evaluations: Evaluations, paths: Sequence[str | Path], notes: list[str]) -> list[Stage1Run]:
    """Every Stage 1 run with evidence behind ``evaluations`` or below ``paths``, in entry order, then by run."""
    found: dict[Path, Stage1Run] = {}
    missing: dict[str, list[int]] = {}

    def load(file: Path) -> Stage1Run | None:
        key = file.resolve()
        if key not in found:
            try:
                found[key] = Stage1Run(key, read_evidence(key))
            except EvidenceFileError as err:
                notes.append(f"Stage 1 evidence skipped: {err}")
                return None
        return found[key]

    order = {label: i for i, label in enumerate(evaluations.labels())}
    for info in evaluations.runs:
        adapter = info.summary.get("adapter_file")
        file = evidence_of_run(info.path, adapter)
        if file is None:
            if adapter:
                missing.setdefault(info.label, []).append(info.run)
            continue
        run = load(file)
        if run is None:
            continue
        if info.label not in run.labels:
            run.labels.append(info.label)
        if info.run != NO_RUN:
            run.run = info.run
    for file in find_evidence([p for p in paths if Path(p).exists()]):
        run = load(file)
        if run is not None and run.run is None and isinstance(run.record.get("seed"), int):
            run.run = run.record["seed"]
    for label, runs in missing.items():
        listed = ", ".join(str(r) for r in sorted(runs) if r != NO_RUN) or "—"
        notes.append(f"{label}: no Stage 1 evidence (stage1_evidence.json) beside the adapter of run(s) {listed}; "
                     "fits made before gaft wrote it, or a log folder that moved, have none")
    for run in found.values():
        run.labels.sort(key=lambda lab: order.get(lab, len(order)))

    def key(run: Stage1Run) -> tuple:
        first = min((order.get(lab, len(order)) for lab in run.labels), default=len(order))
        return (first, run.entry, -1 if run.run is None else run.run, str(run.path))

    return sorted(found.values(), key=key)


def _slug(text: str) -> str:
    return re.sub(r"[^\w.-]+", "_", text).strip("_") or "stage1"


def figure_name(run: Stage1Run) -> str:
    """File name of a run's copied figure inside ``OUT/stage1/``."""
    first = run.labels[0] if run.labels else run.entry
    return f"{_slug(first)}_run{'-' if run.run is None else run.run}.png"


def stage1_table(runs: Sequence[Stage1Run]) -> list[dict[str, Any]]:
    """Rows of the Stage 1 evidence table (:data:`STAGE1_COLUMNS`)."""
    rows = []
    for run in runs:
        r = run.record
        frozen, adapted = r.get("frozen") or {}, r.get("adapted") or {}
        backbone = r.get("backbone") or {}
        figure = run.path.parent / r["figure"] if r.get("figure") else None
        rows.append({
            "entry": run.entry,
            "evaluations": "; ".join(run.labels),
            "run": run.run,
            "backbone": f"{backbone.get('name')}" + (", random init" if r.get("random_init") else ""),
            "adapter_weights": r.get("adapter_weights"),
            "frames": r.get("frames"),
            "frames_geo": r.get("frames_geo"),
            "loss_geo_frozen": frozen.get("loss_geo"),
            "loss_geo_adapted": adapted.get("loss_geo"),
            "corr_frozen": frozen.get("corr"),
            "corr_adapted": adapted.get("corr"),
            "loss_kl": adapted.get("loss_kl"),
            "figure": f"{FIGURES}/{figure_name(run)}" if figure is not None and figure.is_file() else None,
            "path": str(run.path),
        })  # fmt: skip
    return rows


def stage1_markdown(rows: Sequence[dict]) -> str:
    header = ("Stage 1 run", "Run", "Held-out frames", "L_geo frozen", "L_geo adapted", "r(R, M*) frozen",
              "r(R, M*) adapted", "L_KL", "Figure")  # fmt: skip
    body = [
        (
            r["entry"],
            "—" if r["run"] is None else str(r["run"]),
            "—" if r["frames"] is None else f"{r['frames_geo']} / {r['frames']}",
            num(r["loss_geo_frozen"]),
            num(r["loss_geo_adapted"]),
            num(r["corr_frozen"], 3),
            num(r["corr_adapted"], 3),
            num(r["loss_kl"], 5),
            f"[png]({r['figure']})" if r["figure"] else "—",
        )
        for r in rows
    ]
    return markdown_table(header, body)


def figure_files(runs: Sequence[Stage1Run]) -> dict[str, bytes]:
    """``stage1/<name>.png`` → PNG bytes of every run's figure, to write into the report's folder."""
    out = {}
    for run in runs:
        name = run.record.get("figure")
        file = run.path.parent / name if name else None
        if file is not None and file.is_file():
            out[f"{FIGURES}/{figure_name(run)}"] = file.read_bytes()
    return out
