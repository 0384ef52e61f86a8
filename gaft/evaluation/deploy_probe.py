"""The deployable probe: one Stage-2 probe on the whole hazard set, its threshold, and its files.

This module is the deployable probe's one home: :func:`fit_deployable_probe` fits it, :func:`probe_record`
says what ``probe.json`` holds, :func:`save_probe` / :func:`load_probe` write and read it; ``gaft probe
fit`` (:mod:`gaft.pipelines.probe_fit`) and ``gaft export`` call these.

**The fit.** The probe is trained on every row of the feature table (every scenario's positives with
their variants, every normal) with the protocol's probe settings (:class:`gaft.heads.probe.ProbeConfig`,
docs/method.md §9.2). Its threshold is chosen on *held-out* scores of originals, each scored by a probe
that never saw it, by a rule of :mod:`gaft.evaluation.thresholds`, and applied to the probe trained on
everything. Thresholds are on logits. ``threshold_by`` (docs/method.md D9.13, D9.15):

- ``cv`` (default): grouped stratified ``folds``-fold cross-validation over the whole set (group = source
  frame, so a frame and its variants share a fold; D9.4), folds drawn from ``default_rng([seed, 0, 2, 0])``
  (stream 2: no protocol split uses it); F_β-optimal cut. The fold probes see every scenario and 4/5 of
  the rows, as the final probe does, so their scores live on the final probe's scale: the rate of alarms
  the held-out normals show at the cut is what the deployed detector shows on new normal frames.
- ``false_alarms``: the same out-of-fold scores; the cut that keeps alarm onsets on held-out normal
  sequences at or under ``false_alarms_per_1k`` per 1,000 frames under the temporal rule ``alarm``.
- ``loso``: one probe per scenario k, trained on the other scenarios' positives and the normals outside
  part k of the protocol's repetition-0 normal partition, scores scenario k's originals and normal part k.
  Honest for an unseen morphology, but each of these probes is trained on one scenario and half the normals
  and its logits live on *another scale* than the final probe's (on the demo −46.8 vs −1.5 … 3.5): the cut
  can land where every frame alarms. Kept as an option; it warns, and ``estimate.scale_ratio`` (spread of
  the held-out scores over the final probe's spread on the same rows) says how far apart the scales are.

``estimate`` holds F_β, recall, precision, counts, the normal frames' alarm rate and the event metrics at
the cut, on the scores it was chosen on (optimistic about the cut, honest about the rows), and per held-out
part; ``threshold_rule`` the rule, its target and what was measured.

**The files.** ``DIR/probe.safetensors``: ``weight [D]``, ``bias [1]`` (the standardisation folded in:
``logit(h) = h · weight + bias`` with ``weight = w / σ``, ``bias = b − μ · weight``, folded in float64,
stored in float32), ``mean [D]``, ``std [D]`` (for inspection), and the record in the header metadata
``gaft``; ``DIR/probe.json``: the record (``format: gaft-probe``, ``version: 1``, fields in
:data:`gaft.deploy.schema.PROBE_SCHEMA`). Both are written atomically, the JSON last; a reader compares the
two records (a JSON edited or left from an earlier fit is refused, naming the keys), validates every field
with the one schema, refuses other tensors, shapes that do not fit ``dim`` and non-finite values.
"""

from __future__ import annotations

import json
import math
import os
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save as save_safetensors_bytes

from gaft.deploy.schema import PROBE_SCHEMA, check_finite_tensors, finite, validate
from gaft.errors import UserError
from gaft.evaluation.events import parse_alarm
from gaft.evaluation.features import FeatureTable
from gaft.evaluation.protocol import ProtocolConfig
from gaft.evaluation.splits import LosoSplitter, SplitError, grouped_stratified_folds
from gaft.evaluation.thresholds import false_alarm_rule, fbeta_rule, measured
from gaft.heads.probe import Probe, fit_probes
from gaft.io import atomic_write
from gaft.records import differences

THRESHOLD_RULES = ("cv", "false_alarms", "loso")
DEFAULT_RULE = "cv"
SCALE_WARNING_RATIO = 2.0  # warn when the held-out scores spread more than 2× (or less than ½×) the final probe's
_DEPLOY_FOLD_STREAM = 2  # domain separation from the protocol's partition (0) and fold (1) streams
FORMAT, VERSION = "gaft-probe", 1
WEIGHTS_FILE, RECORD_FILE, METADATA_KEY = "probe.safetensors", "probe.json", "gaft"
TENSORS = ("weight", "bias", "mean", "std")


class ThresholdScaleWarning(UserWarning):
    """The held-out scores a threshold was chosen on live on another scale than the deployed probe's."""


class ProbeFileError(UserError, ValueError):
    """A probe file that cannot be read, or a probe that cannot be written; the message names file and key."""


@dataclass
class DeployableProbe:
    """The deployable probe: folded ``weight [D]`` and ``bias``, the threshold and the estimate behind it.

    Attributes:
        weight: [D] float32, the standardisation folded in: ``logit(x) = x · weight + bias``.
        threshold: alarm when ``logit ≥ threshold``; threshold_by: the rule (:data:`THRESHOLD_RULES`).
        estimate: what the held-out originals show at the threshold (see the module docstring).
        threshold_rule: the rule, its target and what was measured (also in the bundle).
        mean, std: the folded standardisation ([D]); probe: the standardised form (after a fit).
        held_out: ``{"rows": [n] row indices, "scores": [n] held-out logits}`` of the scored originals (fit).
        record: ``probe.json`` (read or written); source: the file it was read from.
    """

    weight: np.ndarray
    bias: float
    threshold: float
    threshold_by: str
    estimate: dict[str, Any]
    threshold_rule: dict[str, Any] | None = None
    mean: np.ndarray | None = None
    std: np.ndarray | None = None
    probe: Probe | None = None
    held_out: dict[str, np.ndarray] = field(default_factory=dict)
    record: dict[str, Any] = field(default_factory=dict)
    source: Path | None = None

    @property
    def dim(self) -> int:
        return int(self.weight.shape[0])

    @property
    def pooling(self) -> str:
        return str(self.record["pooling"])

    @property
    def provenance(self) -> dict[str, Any]:
        return dict(self.record["provenance"])

    def scores(self, features: np.ndarray) -> np.ndarray:
        """Logits of feature rows ``[N, D]`` → ``[N]`` float32."""
        return (np.asarray(features, dtype=np.float32) @ self.weight + np.float32(self.bias)).astype(np.float32)

    def alarms(self, features: np.ndarray) -> np.ndarray:
        """``logit ≥ threshold`` of feature rows ``[N, D]`` → ``[N]`` bool."""
        return self.scores(features) >= self.threshold


def fold_probe(probe: Probe) -> tuple[np.ndarray, float]:
    """``(weight [D] float32, bias)`` with the probe's standardisation folded in (computed in float64)."""
    mean, std = probe.mean.double().cpu().numpy(), probe.std.double().cpu().numpy()
    weight = probe.weight.double().cpu().numpy() / std
    bias = float(probe.bias.double().cpu()) - float(mean @ weight)
    return weight.astype(np.float32), bias


def _held_out_masks(table: FeatureTable, cfg: ProtocolConfig, loso: bool):
    """Training mask of each held-out probe ``[M, N]``, the rows each one scores, and their group names."""
    n, orig = len(table), ~table.is_augmented
    if not loso:
        rng = np.random.default_rng([int(cfg.seed), 0, _DEPLOY_FOLD_STREAM, 0])
        fold = grouped_stratified_folds(table.label, table.source, cfg.folds, rng)
        masks = fold[None, :] != np.arange(cfg.folds)[:, None]
        scored = [np.flatnonzero(orig & (fold == f)) for f in range(cfg.folds)]
        return masks, scored, [f"fold {f}" for f in range(cfg.folds)]
    splitter = LosoSplitter(table, seed=cfg.seed, folds=cfg.folds, normal_split_by=cfg.normal_split_by)
    part = splitter.normal_parts(0)  # aligned with the original normals sorted by frame id
    normals = np.flatnonzero(orig & (table.label == 0))
    normals = normals[np.argsort(table.frame_id[normals], kind="stable")]
    masks = np.zeros((splitter.k, n), dtype=bool)
    scored = []
    for k, scenario in enumerate(splitter.scenarios):
        positives = (table.label == 1) & (table.scenario == scenario)
        masks[k] = (table.label == 1) & ~positives
        masks[k, normals[part != k]] = True
        scored.append(np.sort(np.concatenate([np.flatnonzero(positives & orig), normals[part == k]])))
    return masks, scored, list(splitter.scenarios)


def _choose(held: np.ndarray, labels: np.ndarray, sequence: np.ndarray, threshold_by: str, beta: float,
            per_1k: float | None, alarm: tuple[int, int]) -> tuple[float, dict[str, Any]]:
    """The threshold by ``threshold_by`` and the rule's target."""
    if threshold_by == "false_alarms":
        if per_1k is None:
            raise ProbeFileError("--threshold_by false_alarms needs --false_alarms_per_1k X (alarm onsets per "
                                 "1,000 normal frames the robot may show)")
        return false_alarm_rule(held, labels, sequence, per_1k, alarm), {"false_alarms_per_1k": float(per_1k)}
    return fbeta_rule(held, labels, beta), {"beta": float(beta)}


def degenerate_probe(f2: float, prevalence: float, beta: float) -> dict[str, Any]:
    """``always_hazard_f2`` of the held-out rows and, when the probe's F2 is no better, a ``degenerate`` warning.

    A probe whose held-out F2 does not beat an alarm on every frame carries nothing its backbone's features
    give about unseen hazard types (docs/method.md §16): the probe fit says so, the bundle records it, detect
    prints it.
    """
    from gaft.evaluation.metrics import always_positive_fbeta

    always = float(always_positive_fbeta(prevalence, beta)) if prevalence > 0 else 0.0
    out: dict[str, Any] = {"always_hazard_f2": always}
    if not f2 > always:
        out["degenerate"] = (f"the deployable probe is no better than always-hazard on held-out scenarios: F{beta:g} "
                             f"{f2:.4f} against {always:.4f} for an alarm on every frame; its alarms say little "
                             "about hazard types it was not fitted on")
    return out


def fit_deployable_probe(
    table: FeatureTable, config: ProtocolConfig | None = None, threshold_by: str = DEFAULT_RULE,
    false_alarms_per_1k: float | None = None, alarm: str | tuple[int, int] = "1/1",
) -> DeployableProbe:
    """Train the deployable probe on every row of ``table`` and choose its threshold (see the module docstring).

    Args:
        table: features of the whole hazard set (originals and variants).
        config: the protocol settings; ``probe``, ``beta``, ``folds``, ``seed``, ``normal_split_by`` and
            ``device`` are used.
        threshold_by: ``cv``, ``false_alarms`` or ``loso``.
        false_alarms_per_1k: the budget of ``false_alarms``; alarm: the temporal rule ``k/n`` it and the
            event metrics are measured under.

    All probes (the held-out ones and the final one) train in one :func:`gaft.heads.probe.fit_probes` call.
    """
    cfg = ProtocolConfig.coerce(config)
    if threshold_by not in THRESHOLD_RULES:
        raise ValueError(f"threshold_by must be one of {', '.join(THRESHOLD_RULES)}, got {threshold_by!r}")
    k_n = parse_alarm(alarm)
    masks, scored, names = _held_out_masks(table, cfg, loso=threshold_by == "loso")
    empty = [names[i] for i, m in enumerate(masks) if len(np.unique(table.label[m])) < 2]
    if empty:
        raise SplitError(f"threshold_by={threshold_by}: the training rows of {', '.join(empty)} lack a class")
    every = np.ones((1, len(table)), dtype=bool)
    groups = np.arange(len(masks) + 1)  # each probe on its own rows: the held-out ones skip what they never see
    probes = fit_probes(table.features, table.label, np.concatenate([masks, every]), cfg.probe, groups=groups,
                        device=cfg.device)
    held = np.concatenate([probes.scores(table.features[r])[m].cpu().numpy() for m, r in enumerate(scored)])
    held, rows = held.astype(np.float64), np.concatenate(scored)
    labels = table.label[rows].astype(np.int64)
    sequence = table.sequence[rows] if table.sequence is not None else np.full(len(rows), "")
    if not np.isfinite(held).all():
        raise ProbeFileError(f"{table.origin}: the held-out probes' scores are not finite (NaN or inf)")
    threshold, target = _choose(held, labels, sequence, threshold_by, cfg.beta, false_alarms_per_1k, k_n)
    final = probes.probe(len(masks))
    final_held = final.scores(table.features[rows]).cpu().numpy().astype(np.float64)
    at_cut = measured(held, labels, sequence, threshold, cfg.beta, k_n)
    estimate: dict[str, Any] = {"threshold_by": threshold_by, "beta": float(cfg.beta), "scored_originals": len(rows),
                                **at_cut, "scale_ratio": float(np.std(held) / max(np.std(final_held), 1e-12))}
    estimate["per_held_out"], start = [], 0
    for name, r in zip(names, scored):
        part = slice(start, start + len(r))
        start += len(r)
        y = labels[part]
        entry = {"held_out": name, "positives": int(y.sum()), "normals": int((y == 0).sum())}
        estimate["per_held_out"].append({**entry, **measured(held[part], y, sequence[part], threshold, cfg.beta,
                                                             k_n)})
    orig = np.flatnonzero(~table.is_augmented)
    train_scores = final.scores(table.features[orig]).cpu().numpy().astype(np.float64)
    estimate["train_f2"] = measured(train_scores, table.label[orig], np.full(len(orig), ""), threshold,
                                    cfg.beta)["f2"]
    estimate.update(degenerate_probe(float(estimate["f2"]), float(labels.mean()) if len(labels) else 0.0, cfg.beta))
    rule = {"rule": threshold_by, "scores": "loso held-out probes" if threshold_by == "loso" else
            "grouped out-of-fold scores (cv)", "target": {**target, "alarm": f"{k_n[0]}/{k_n[1]}"},
            "measured": {k: at_cut[k] for k in ("f2", "recall", "precision", "normal_alarm_rate", "event_recall",
                                                "mean_lead_frames", "false_alarms_per_1k", "false_alarms",
                                                "normal_frames", "events")}}
    ratio = estimate["scale_ratio"]
    spread = f"the held-out scores spread {ratio:.3g}x the final probe's on the same rows"
    if threshold_by == "loso":
        rule["warning"] = ("threshold_by loso: each loso probe is trained on one scenario and part of the normals, "
                           f"so its logits may live on another scale than the final probe's ({spread}); the "
                           "deployed alarm rate may differ from the estimate (threshold_by cv is scale-consistent)")
    elif not 1 / SCALE_WARNING_RATIO <= ratio <= SCALE_WARNING_RATIO:
        rule["warning"] = f"{spread}: the deployed alarm rate may differ from the estimate"
    if "warning" in rule:
        warnings.warn(rule["warning"], ThresholdScaleWarning, stacklevel=2)
    weight, bias = fold_probe(final)
    fitted = DeployableProbe(
        weight=weight, bias=bias, threshold=threshold, threshold_by=threshold_by, estimate=estimate,
        threshold_rule=rule, mean=final.mean.cpu().numpy(), std=final.std.cpu().numpy(),
        probe=Probe(mean=final.mean.cpu(), std=final.std.cpu(), weight=final.weight.cpu(), bias=final.bias.cpu()),
        held_out={"rows": rows, "scores": held},
    )
    _check_fitted(fitted, table.origin)
    return fitted


def _check_fitted(probe: DeployableProbe, source: object) -> None:
    """Refuse a probe whose weights, bias or threshold are not finite, naming the key (where it enters)."""
    finite(probe.threshold, "threshold", source, ProbeFileError)
    finite(probe.bias, "bias", source, ProbeFileError)
    tensors = {"weight": torch.from_numpy(np.asarray(probe.weight, dtype=np.float32))}
    check_finite_tensors(tensors, source, ProbeFileError)


# the record and the files -------------------------------------------------------------------------


def probe_record(fitted: DeployableProbe, *, pooling: str, preprocess: Mapping[str, Any],
                 provenance: Mapping[str, Any], training: Mapping[str, Any] | None = None,
                 method: str | None = None) -> dict[str, Any]:
    """``probe.json`` of ``fitted`` (format and version included): what the probe is and where it came from."""
    return {
        "format": FORMAT, "version": VERSION, "method": method, "pooling": pooling, "dim": fitted.dim,
        "threshold": float(fitted.threshold), "alarm": "logit >= threshold", "threshold_by": fitted.threshold_by,
        "threshold_rule": fitted.threshold_rule, "estimate": fitted.estimate, "training": dict(training or {}),
        "preprocess": {"size": int(preprocess["size"]), "crop": int(preprocess["crop"])},
        "provenance": dict(provenance),
    }


def _json(record: Mapping[str, Any]) -> str:
    def clean(value: Any) -> Any:  # NaN is not JSON: an undefined metric is null
        if isinstance(value, float) and not math.isfinite(value):
            return None
        if isinstance(value, Mapping):
            return {k: clean(v) for k, v in value.items()}
        return [clean(v) for v in value] if isinstance(value, list | tuple) else value

    return json.dumps(clean(record), indent=2, default=str)


def save_probe(directory: str | os.PathLike, probe: DeployableProbe, record: Mapping[str, Any]) -> Path:
    """Write ``DIRECTORY/probe.safetensors`` then ``probe.json`` (each atomically, the record last)."""
    source = Path(directory) / RECORD_FILE
    _check_fitted(probe, source)
    text = _json(record)
    validate(json.loads(text), PROBE_SCHEMA, source, ProbeFileError)
    tensors = {"weight": torch.as_tensor(np.asarray(probe.weight, dtype=np.float32)).contiguous(),
               "bias": torch.tensor([probe.bias], dtype=torch.float32)}
    if probe.mean is not None and probe.std is not None:
        tensors["mean"] = torch.as_tensor(np.asarray(probe.mean, dtype=np.float32)).contiguous()
        tensors["std"] = torch.as_tensor(np.asarray(probe.std, dtype=np.float32)).contiguous()
    directory = Path(directory)
    if directory.exists() and not directory.is_dir():
        raise ProbeFileError(f"{directory}: the probe's output folder is a file")
    directory.mkdir(parents=True, exist_ok=True)
    atomic_write(directory / WEIGHTS_FILE, save_safetensors_bytes(tensors, metadata={METADATA_KEY: text}))
    atomic_write(directory / RECORD_FILE, text + "\n")
    probe.record, probe.source = json.loads(text), directory / WEIGHTS_FILE
    return directory


def _read_records(weights: Path) -> tuple[dict[str, Any], Path]:
    """The header's record, checked against ``probe.json`` beside it when there is one."""
    try:
        with safe_open(str(weights), framework="pt", device="cpu") as handle:
            header = (handle.metadata() or {}).get(METADATA_KEY)
    except (SafetensorError, OSError, ValueError) as err:
        raise ProbeFileError(f"{weights}: not a readable safetensors file ({err})") from err
    side = weights.with_suffix(".json")
    try:
        written = json.loads(side.read_text()) if side.is_file() else None
    except (json.JSONDecodeError, UnicodeDecodeError, OSError) as err:
        raise ProbeFileError(f"{side}: not a readable JSON record ({err})") from err
    try:
        record = json.loads(header) if header is not None else None
    except json.JSONDecodeError as err:
        raise ProbeFileError(f"{weights}: the record in its header is not valid JSON ({err})") from err
    if record is None and written is None:
        raise ProbeFileError(f"{weights}: no probe record (neither {side.name} nor a header record)")
    if record is not None and written is not None and record != written:
        lines = differences(record, written, "{key}: {recorded} in the safetensors header, {requested} in "
                                             f"{side.name}")
        raise ProbeFileError(f"{side} does not describe the weights beside it (edited, or left from another fit); "
                             f"rerun 'gaft probe fit'. Differing: " + "; ".join(lines))
    return (written, side) if record is None else (record, side if written is not None else weights)


def load_probe(path: str | os.PathLike) -> DeployableProbe:
    """Read a probe (its directory, ``probe.safetensors`` or ``probe.json``); errors name the file and key."""
    path = Path(path)
    weights = path / WEIGHTS_FILE if path.is_dir() else path.with_suffix(".safetensors")
    if not weights.is_file():
        raise ProbeFileError(f"{path}: no deployable probe here (expected {weights}; write one with 'gaft probe fit')")
    record, source = _read_records(weights)
    validate(record, PROBE_SCHEMA, source, ProbeFileError)
    if record["version"] != VERSION:
        raise ProbeFileError(f"{source}: probe format version {record['version']}; this gaft reads {VERSION}")
    with safe_open(str(weights), framework="pt", device="cpu") as handle:
        tensors = {key: handle.get_tensor(key) for key in handle.keys()}
    dim = record["dim"]
    shapes = {"weight": [dim], "bias": [1], "mean": [dim], "std": [dim]}
    lines = [f"unexpected tensor {k!r}" for k in sorted(set(tensors) - set(TENSORS))]
    lines += [f"tensor {k!r} is missing" for k in ("weight", "bias") if k not in tensors]
    lines += [f"tensor {k!r} has shape {list(t.shape)}, expected {shapes[k]} (dim {dim})"
              for k, t in tensors.items() if k in shapes and list(t.shape) != shapes[k]]
    if lines:
        raise ProbeFileError(f"{weights}: " + "; ".join(lines) + f" (a probe holds {', '.join(TENSORS)})")
    check_finite_tensors(tensors, weights, ProbeFileError)
    mean, std = (tensors[k].float().numpy() if k in tensors else None for k in ("mean", "std"))
    return DeployableProbe(
        weight=tensors["weight"].float().numpy(), bias=float(tensors["bias"][0]), threshold=float(record["threshold"]),
        threshold_by=str(record["threshold_by"]), estimate=dict(record["estimate"]),
        threshold_rule=record.get("threshold_rule"), mean=mean, std=std, record=record, source=weights,
    )
