"""The export gate: does every exported form of the detector behave like the trained model on a hazard set?

``gaft export ... --check HAZARD_SET`` runs, on every frame of the set (docs/method.md D9.16):

- ``eager``: the model as trained: the backbone with its adapter *unmerged* and the probe, on the
  OpenCV preprocessing the probe's features were made with (the reference);
- ``bundle``: the network rebuilt from the bundle's record and tensors (LoRA merged), same images;
- ``onnx`` / ``onnx_int8``: each exported graph in ONNX Runtime on the raw uint8 frames (preprocessing
  inside the graph).

For each it reports max |Δlogit| against eager, the frames whose decision (``logit ≥ threshold``) differs,
and the event metrics of :mod:`gaft.evaluation.events` under the alarm rule ``k/n``: event recall, mean
lead (frames), false alarms per 1,000 normal frames. A form fails when it leaves a budget of
:class:`GateBudget`; the export then writes nothing (:mod:`gaft.pipelines.export`). The comparison goes
into the bundle's record (``check``) when it passes.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from gaft.data.hazard import HazardManifest
from gaft.data.preprocess import normalize_rgb, preprocess
from gaft.deploy.network import DetectorNetwork
from gaft.errors import UserError
from gaft.evaluation.events import evaluate_events, parse_alarm
from gaft.io import file_sha256


class ExportGateError(UserError, ValueError):
    """A gate that cannot run as asked (a budget out of range)."""


@dataclass(frozen=True)
class GateBudget:
    """How far an exported form may stray from the eager model on the check set.

    Attributes:
        max_logit_delta: max |Δlogit| of the float32 forms (bundle, fp32 graph): float rounding of another
            summation order and the merged LoRA weights stays far below it.
        max_logit_delta_int8: the same for the int8 graph (quantised weights move logits by design).
        max_decision_changes: share of frames whose alarm decision may differ from eager.
        max_event_recall_drop: how much lower the event recall may be (absolute).
        max_lead_drop_frames: how much shorter the mean lead may be (frames).
        max_false_alarm_increase_per_1k: how many more false alarms per 1,000 normal frames.
    """

    max_logit_delta: float = 1e-3
    max_logit_delta_int8: float = 0.5
    max_decision_changes: float = 0.01
    max_event_recall_drop: float = 0.0
    max_lead_drop_frames: float = 1.0
    max_false_alarm_increase_per_1k: float = 1.0

    def __post_init__(self) -> None:
        for key, value in asdict(self).items():
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) or value < 0:
                raise ExportGateError(f"--budget.{key} must be a finite number >= 0, got {value!r}")


@dataclass
class CheckSet:
    """The frames of a hazard set in manifest order, with what the event metrics need."""

    root: Path
    frames: list[np.ndarray]  # uint8 RGB [H, W, 3]
    label: np.ndarray  # [N]
    sequence: np.ndarray  # [N] str
    manifest_sha256: str

    @classmethod
    def load(cls, root: str | Path) -> CheckSet:
        manifest = HazardManifest.load(root)
        frames = [manifest.read_rgb(i) for i in range(len(manifest))]
        return cls(root=Path(root), frames=frames, label=manifest.labels.astype(np.int64),
                   sequence=np.array([r.sequence for r in manifest.rows], dtype=str),
                   manifest_sha256=file_sha256(manifest.root / "manifest.csv"))


def network_logits(network: DetectorNetwork, frames: list[np.ndarray], size: int, crop: int,
                   batch: int = 8) -> np.ndarray:
    """Logits ``[N]`` of ``network`` on ``frames`` with the OpenCV preprocessing of docs/method.md §3."""
    out = []
    with torch.inference_mode():
        for start in range(0, len(frames), batch):
            images = np.stack([preprocess(rgb=f, size=size, crop=crop).rgb for f in frames[start:start + batch]])
            out.append(network(torch.from_numpy(normalize_rgb(images)))[0].float().numpy())
    return np.concatenate(out).astype(np.float64)


def graph_logits(path: Path, frames: list[np.ndarray], batch: int = 8) -> np.ndarray:
    """Logits ``[N]`` of the ONNX graph at ``path`` on uint8 ``frames`` (ONNX Runtime, CPU, torch's thread count)."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = torch.get_num_threads()
    session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    out = [session.run(["logit"], {"rgb": np.stack(frames[s:s + batch])})[0] for s in range(0, len(frames), batch)]
    return np.concatenate(out).astype(np.float64)


def _clean(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


def form_metrics(logits: np.ndarray, threshold: float, check: CheckSet, alarm: tuple[int, int]) -> dict[str, Any]:
    """Event metrics of one form's logits on the check set."""
    above = logits >= threshold
    events = evaluate_events(above, check.label, check.sequence, k=alarm[0], n=alarm[1], names=False)
    return {"frames_in_alarm": int(above.sum()), "event_recall": _clean(events.event_recall),
            "mean_lead_frames": _clean(events.mean_lead_frames),
            "false_alarms_per_1k": _clean(events.false_alarms_per_1k), "events": events.events}


def _worse(value: float | None, reference: float | None, allowed: float, lower_is_worse: bool) -> float | None:
    """How far ``value`` is past ``reference`` beyond ``allowed`` (None: within, or not defined)."""
    if value is None or reference is None:
        return None
    gap = (reference - value) if lower_is_worse else (value - reference)
    return gap if gap > allowed + 1e-12 else None


def compare(name: str, logits: np.ndarray, eager: np.ndarray, threshold: float, check: CheckSet,
            alarm: tuple[int, int], budget: GateBudget, reference: dict[str, Any]) -> dict[str, Any]:
    """One form against eager: the numbers and the budgets it leaves (``failures``)."""
    delta = float(np.max(np.abs(logits - eager))) if len(eager) else 0.0
    changes = int(np.sum((logits >= threshold) != (eager >= threshold)))
    entry = {"max_abs_logit_delta": delta if math.isfinite(delta) else None, "decision_changes": changes,
             **form_metrics(logits, threshold, check, alarm)}
    limit = budget.max_logit_delta_int8 if name.endswith("int8") else budget.max_logit_delta
    failures = []
    if not math.isfinite(delta) or delta > limit:
        failures.append(f"max |Δlogit| {delta:.3g} > {limit:g}")
    if changes > budget.max_decision_changes * len(eager):
        failures.append(f"{changes} of {len(eager)} frame decisions differ (budget "
                        f"{budget.max_decision_changes:.0%})")
    checks = [("event_recall", budget.max_event_recall_drop, True, "event recall"),
              ("mean_lead_frames", budget.max_lead_drop_frames, True, "mean lead (frames)"),
              ("false_alarms_per_1k", budget.max_false_alarm_increase_per_1k, False, "false alarms per 1k")]
    for key, allowed, lower_is_worse, words in checks:
        gap = _worse(entry[key], reference[key], allowed, lower_is_worse)
        if gap is not None:
            failures.append(f"{words} {entry[key]:.3g} vs {reference[key]:.3g} eager (allowed {allowed:g})")
    entry.update(passed=not failures, failures=failures)
    return entry


def run_gate(eager: DetectorNetwork, bundle: DetectorNetwork, graphs: dict[str, Path], check: CheckSet,
             threshold: float, size: int, crop: int, alarm: str | tuple[int, int] = "1/1",
             budget: GateBudget | None = None) -> dict[str, Any]:
    """The comparison record (``check`` in ``detector.json``); ``passed`` says whether every form kept the budgets."""
    budget, k_n = budget or GateBudget(), parse_alarm(alarm)
    reference = network_logits(eager, check.frames, size, crop)
    eager_metrics = form_metrics(reference, threshold, check, k_n)
    forms = {"bundle": network_logits(bundle, check.frames, size, crop)}
    forms.update({name: graph_logits(path, check.frames) for name, path in graphs.items()})
    results = {name: compare(name, logits, reference, threshold, check, k_n, budget, eager_metrics)
               for name, logits in forms.items()}
    return {"set": str(check.root), "manifest_sha256": check.manifest_sha256, "frames": len(check.frames),
            "alarm": f"{k_n[0]}/{k_n[1]}", "threshold": float(threshold), "budget": asdict(budget),
            "eager": eager_metrics, "forms": results, "passed": all(r["passed"] for r in results.values())}


def gate_failure(report: dict[str, Any]) -> str:
    """One line naming every form that failed and how."""
    failed = [f"{name}: {', '.join(r['failures'])}" for name, r in report["forms"].items() if not r["passed"]]
    return (f"the export gate failed on {report['set']} ({report['frames']} frames, alarm {report['alarm']}): "
            + "; ".join(failed) + "; nothing was written")
