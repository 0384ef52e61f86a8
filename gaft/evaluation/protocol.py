"""The repeated-LOSO hazard protocol on cached features (docs/method.md §9).

For every repetition and direction (:mod:`gaft.evaluation.splits`): train one probe per inner fold
and score that fold's held-out originals; choose the F_β-optimal threshold on the pooled out-of-fold
scores; refit the probe on the whole outer training set; apply it with that threshold to the test set.
All probes of a chunk of repetitions (inner and outer, every direction) are trained by one call of
:func:`gaft.heads.probe.fit_probes` (:mod:`gaft.evaluation.chunk`); progress and TensorBoard logs are
:mod:`gaft.evaluation.protocol_log`'s.

A method whose backbone is trained inside the protocol (the supervised baselines of docs/method.md §10) has one
feature table per (repetition, direction): ``run_protocol(frames, out, config, meta, features_for=fn)`` asks
``fn(repetition, direction)`` for that table, only for pairs not yet in ``results.csv``, and evaluates
each pair on its own (a chunk of one split), with the same splits, threshold rule and files.

Output directory:

- ``protocol.json``: the settings; a rerun with different settings is refused, naming the keys.
- ``results.csv``: one row per (repetition, direction), rewritten atomically after every chunk, with the
  event-level columns of the held-out test set (:func:`gaft.evaluation.chunk.event_columns`). A
  rerun continues at the first unfinished repetition, so an interrupted evaluation ends with the
  same file as an uninterrupted one. Chunks are aligned to multiples of ``chunk`` and always train
  their full width, so floating-point results do not depend on where a run was interrupted. With
  ``features_for`` the file is rewritten after every pair and a rerun evaluates only missing pairs.
- ``summary.json``: means and SDs over repetitions, counts, trivial references and notes.
- ``tensorboard/``: per-repetition F2 and its running mean, the first repetition's PR curves, hparams.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gaft.errors import UserError
from gaft.evaluation import schema
from gaft.evaluation.chunk import ChunkOutput, evaluate_chunk
from gaft.evaluation.features import FeatureTable, load_features
from gaft.evaluation.protocol_log import log_chunk, log_hparams, progress_bar, tensorboard_writer
from gaft.evaluation.schema import RESULT_COLUMNS, RESULTS_FILE, SUMMARY_FILE
from gaft.evaluation.splits import LosoSplitter
from gaft.evaluation.summary import SUMMARY_PASSTHROUGH, summarise, summary_notes
from gaft.heads.probe import ProbeConfig
from gaft.io import atomic_write
from gaft.records import differences

PROTOCOL_FILE = "protocol.json"
BACKENDS = ("batched", "sequential")


class ProtocolError(UserError, ValueError):
    """The output directory holds an evaluation with other settings, or a setting is invalid."""


# results file -----------------------------------------------------------------------------------


def read_results(path: Path) -> list[dict[str, Any]]:
    """Rows of an existing ``results.csv`` (typed), in file order; a malformed file is a :class:`ProtocolError`.

    A file without the event-level columns (written before them) is refused too: resuming it would mix
    rows with and without them.
    """
    try:
        missing = schema.missing_columns(path)
        if missing:
            raise schema.ResultsFileError(f"{path}, line 1: missing column(s) {', '.join(missing)} (a results file "
                                          "of an earlier gaft cannot be resumed)")
        return schema.read_results(path)
    except schema.ResultsFileError as err:
        raise ProtocolError(f"{err}; delete the file to start over") from err


def _complete_prefix(rows: list[dict[str, Any]], k: int) -> int:
    """First repetition that does not have all k directions recorded."""
    seen: dict[int, set[int]] = {}
    for row in rows:
        seen.setdefault(row["repetition"], set()).add(row["direction"])
    r = 0
    while seen.get(r) == set(range(k)):
        r += 1
    return r


def _check_settings(out: Path, settings: dict[str, Any]) -> None:
    file = out / PROTOCOL_FILE
    if not file.is_file():
        if (out / RESULTS_FILE).is_file():
            raise ProtocolError(f"{out / RESULTS_FILE} exists without {PROTOCOL_FILE}; use an empty output directory")
        return
    try:
        recorded = json.loads(file.read_text()).get("settings", {})
    except (json.JSONDecodeError, AttributeError) as err:
        raise ProtocolError(f"{file}: not a protocol record ({err})") from err
    differing = differences(recorded, settings)
    if differing:
        raise ProtocolError(
            f"{out} holds an evaluation with other settings; use another output directory or the same settings. "
            "Differing: " + "; ".join(differing)
        )


def check_folder(out_dir: str | Path, config: ProtocolConfig | Mapping[str, Any] | None, method: str,
                 run: int | None) -> None:
    """Refuse, before any work, an output folder that holds the evaluation of another method, run or protocol.

    The settings that depend on the features (their fingerprint, the scenarios) are checked later by
    :func:`run_protocol`; these are the ones known before a backbone runs, so that a rerun into the wrong
    folder replaces nothing (feature files included).
    """
    file = Path(out_dir) / PROTOCOL_FILE
    if not file.is_file():
        return
    cfg = ProtocolConfig.coerce(config)
    try:
        recorded = json.loads(file.read_text()).get("settings", {})
    except (json.JSONDecodeError, AttributeError) as err:
        raise ProtocolError(f"{file}: not a protocol record ({err})") from err
    requested = {"seed": int(cfg.seed), "folds": int(cfg.folds), "beta": float(cfg.beta),
                 "normal_split_by": cfg.normal_split_by, "probe": cfg.probe.to_dict(), "chunk": int(cfg.chunk),
                 "backend": cfg.backend, "method": method, "run": run}
    differing = differences({k: recorded.get(k) for k in requested}, json.loads(json.dumps(requested)))
    if differing:
        raise ProtocolError(f"{out_dir} holds the evaluation of another method, run or protocol; use another "
                            "output folder (nothing was changed). Differing: " + "; ".join(differing))


@dataclass
class ProtocolConfig:
    """Settings of the repeated-LOSO protocol; the defaults are the paper's (docs/method.md §9).

    Args:
        repetitions: R, repetitions to have when done.
        seed: protocol seed; splits depend on (seed, repetition) only, so methods pair.
        folds: inner cross-validation folds.
        beta: β of F_β (the result column is named ``f2`` whatever β is).
        normal_split_by: ``frame`` or ``sequence`` (whole approach runs go to one side).
        chunk: repetitions whose probes train in one batch (memory grows with it).
        probe: probe training settings.
        tensorboard: write TensorBoard logs under ``OUT/tensorboard``.
        progress: show a progress bar over repetitions.
        backend: ``batched`` (:func:`gaft.heads.probe.fit_probes`) or ``sequential`` (the oracle).
        device: where the batched backend trains (``None``: CPU; e.g. ``cuda``).
    """

    repetitions: int = 50
    seed: int = 0
    folds: int = 5
    beta: float = 2.0
    normal_split_by: str = "frame"
    chunk: int = 10
    probe: ProbeConfig = field(default_factory=ProbeConfig)
    tensorboard: bool = True
    progress: bool = True
    backend: str = "batched"
    device: str | None = None

    def __post_init__(self) -> None:
        if isinstance(self.probe, Mapping):
            self.probe = ProbeConfig(**self.probe)
        if self.backend not in BACKENDS:
            raise ProtocolError(f"protocol.backend must be one of {BACKENDS}, got {self.backend!r}")
        if self.repetitions < 1 or self.chunk < 1:
            raise ProtocolError(f"protocol.repetitions and protocol.chunk must be at least 1, got {self.repetitions} "
                                f"and {self.chunk}")
        if not math.isfinite(self.beta) or self.beta <= 0:
            raise ProtocolError(f"protocol.beta must be a positive number, got {self.beta}")
        if self.normal_split_by not in ("frame", "sequence"):
            raise ProtocolError(f"protocol.normal_split_by must be 'frame' or 'sequence', got {self.normal_split_by!r}")

    @classmethod
    def coerce(cls, value: ProtocolConfig | Mapping[str, Any] | None) -> ProtocolConfig:
        """A config from itself, a mapping of its fields (unknown keys are refused by name), or ``None``."""
        if value is None:
            return cls()
        if isinstance(value, cls):
            return value
        if not isinstance(value, Mapping):
            raise TypeError(f"protocol must be a ProtocolConfig or a mapping, got {type(value).__name__}")
        unknown = sorted(set(value) - set(cls.__dataclass_fields__))
        if unknown:
            raise ProtocolError(f"unknown protocol key(s) {unknown}; known: {sorted(cls.__dataclass_fields__)}")
        return cls(**value)


def run_protocol(
    features: FeatureTable | str | Path,
    out_dir: str | Path,
    config: ProtocolConfig | Mapping[str, Any] | None = None,
    meta: Mapping[str, Any] | None = None,
    features_for: Callable[[int, int], FeatureTable] | None = None,
    method_settings: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Run (or continue) the repeated-LOSO protocol on a feature table; returns the summary.

    Args:
        features: a :class:`FeatureTable` or the path of a feature file; with ``features_for``, the table
            that defines the rows (its ``features`` are not used and may have zero columns).
        out_dir: output directory (created; resumed when it holds the same protocol).
        config: the protocol settings (:class:`ProtocolConfig`; default: the paper's).
        meta: what the summary records about the evaluated method: ``method``, ``run`` and ``adapter_params``
            (default: the features' ``meta``), ``notes`` (appended to the summary's notes), and any further
            top-level keys of ``summary.json`` (e.g. ``group``/``setting`` of an ablation).
        features_for: ``(repetition, direction) -> FeatureTable`` with the rows of ``features`` in the same
            order: each pair is evaluated on its own features (a method trained per split). It is called
            only for pairs missing from ``results.csv``, in (repetition, direction) order; ``chunk`` and the
            progress bar do not apply (the callable reports its own progress).
        method_settings: settings of the method that produces the features (e.g. its training); recorded
            in ``protocol.json`` and compared on resume like the protocol's own.
    """
    table = features if isinstance(features, FeatureTable) else load_features(features)
    cfg = ProtocolConfig.coerce(config)
    given = dict(meta or {})
    notes_extra = [str(n) for n in given.pop("notes", None) or []]
    splitter = LosoSplitter(table, seed=cfg.seed, folds=cfg.folds, normal_split_by=cfg.normal_split_by)
    table_meta = table.meta
    method = given.pop("method", None) or table_meta.get("method") or "unknown"
    run = given.pop("run", None)
    run = table_meta.get("run") if run is None else run
    adapter_params = given.pop("adapter_params", None)
    adapter_params = int(table_meta.get("adapter_params") or 0) if adapter_params is None else int(adapter_params)
    settings = _settings(table, splitter, cfg, method, run, features_for is not None, method_settings)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    _check_settings(out, settings)
    atomic_write(
        out / PROTOCOL_FILE,
        json.dumps({"settings": settings, "repetitions": int(cfg.repetitions), "columns": list(RESULT_COLUMNS)},
                   indent=2),
    )

    k = splitter.k
    rows = read_results(out / RESULTS_FILE) if (out / RESULTS_FILE).is_file() else []
    writer = tensorboard_writer(out) if cfg.tensorboard else None
    try:
        if features_for is not None:
            rows = _run_per_split(table, splitter, features_for, rows, out, cfg, writer)
        else:
            rows = _run_chunks(table, splitter, rows, out, cfg, writer)
    except BaseException:
        if writer is not None:
            writer.close()
        raise

    header = {"method": method, "run": run, "adapter_params": adapter_params, "pooling": table_meta.get("pooling")}
    header.update({key: table_meta[key] for key in SUMMARY_PASSTHROUGH if key in table_meta})
    header.update(given)
    notes = summary_notes(table, cfg.beta, cfg.normal_split_by, cfg.backend, k) + notes_extra
    summary = summarise(rows, table, settings, cfg.repetitions, header, notes)
    atomic_write(out / SUMMARY_FILE, json.dumps(summary, indent=2))
    if writer is not None:
        log_hparams(writer, settings, summary)
        writer.close()
    return summary


def _settings(table: FeatureTable, splitter: LosoSplitter, cfg: ProtocolConfig, method: str, run: int | None,
              per_split: bool, method_settings: Mapping[str, Any] | None) -> dict[str, Any]:
    """``protocol.json``'s settings (plain JSON values): what a resumed evaluation must share."""
    return json.loads(
        json.dumps(
            {
                "seed": int(cfg.seed),
                "folds": int(cfg.folds),
                "beta": float(cfg.beta),
                "normal_split_by": cfg.normal_split_by,
                "scenarios": splitter.scenarios,
                "probe": cfg.probe.to_dict(),
                "chunk": int(cfg.chunk),
                "backend": cfg.backend,
                "device": str(cfg.device or "cpu"),
                "features": table.fingerprint(),
                "method": method,
                "run": run,
                # keys only present when used, so the protocol.json of earlier evaluations still matches
                **({"features_per_split": True} if per_split else {}),
                **({"method_settings": dict(method_settings)} if method_settings is not None else {}),
            }
        )
    )


def _run_chunks(table, splitter, rows, out, cfg: ProtocolConfig, writer) -> list[dict[str, Any]]:
    """Evaluate the missing repetitions on one feature table, a chunk of repetitions per probe batch."""
    repetitions, chunk = cfg.repetitions, cfg.chunk
    start = _complete_prefix(rows, splitter.k)
    rows = [r for r in rows if r["repetition"] < start]
    bar = progress_bar(cfg.progress, repetitions, min(start, repetitions))
    try:
        first_chunk = start // chunk
        for c in range(first_chunk, -(-repetitions // chunk)):
            block = range(c * chunk, (c + 1) * chunk)  # full aligned width, see module docstring
            splits = [sp for r in block for sp in splitter.splits(r)]
            result = evaluate_chunk(table, splits, cfg.folds, cfg.beta, cfg.probe, cfg.backend, cfg.device)
            keep = [r for r in result.rows if start <= r["repetition"] < repetitions]
            rows.extend(keep)
            atomic_write(out / RESULTS_FILE, schema.results_text(rows))
            if writer is not None:
                log_chunk(writer, rows, keep, result, splitter.scenarios)
            if bar is not None:
                bar[0].update(bar[1], advance=len({r["repetition"] for r in keep}))
    finally:
        if bar is not None:
            bar[0].stop()
    return rows


def _check_same_rows(frames: FeatureTable, table: FeatureTable, repetition: int, direction: int) -> None:
    if not isinstance(table, FeatureTable):
        raise ProtocolError(f"features_for({repetition}, {direction}) must return a FeatureTable, "
                            f"got {type(table).__name__}")
    same = len(table) == len(frames) and all(
        np.array_equal(getattr(table, key), getattr(frames, key))
        for key in ("frame_id", "label", "scenario", "source", "is_augmented")
    )
    if not same:
        raise ProtocolError(
            f"features_for({repetition}, {direction}) returned {table.origin} with other rows than the protocol's "
            f"table ({len(table)} vs {len(frames)} rows, or another order); the splits index the same rows"
        )


def _run_per_split(frames, splitter, features_for, rows, out, cfg: ProtocolConfig, writer) -> list[dict[str, Any]]:
    """Evaluate every missing (repetition, direction) on the table ``features_for`` gives for it."""
    done = {(r["repetition"], r["direction"]) for r in rows}
    scores: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
    for rep in range(cfg.repetitions):
        new = []
        for sp in splitter.splits(rep):
            if (rep, sp.direction) in done:
                continue
            table = features_for(rep, sp.direction)
            _check_same_rows(frames, table, rep, sp.direction)
            result = evaluate_chunk(table, [sp], cfg.folds, cfg.beta, cfg.probe, cfg.backend, cfg.device)
            new.extend(result.rows)
            scores.update(result.test_scores)
            rows = sorted([*rows, *result.rows], key=lambda r: (r["repetition"], r["direction"]))
            done.add((rep, sp.direction))
            atomic_write(out / RESULTS_FILE, schema.results_text(rows))
        if writer is not None and new and all((rep, d) in done for d in range(splitter.k)):
            log_chunk(writer, rows, [r for r in rows if r["repetition"] == rep], ChunkOutput(new, scores),
                       splitter.scenarios)
    return rows


