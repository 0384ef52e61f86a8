"""Reports from run directories (SPEC §11): Tables 1-3 and Figure 2 as Markdown, CSV and PNG.

:func:`build_report` reads every run directory below the given paths, computes the statistics of
:mod:`gaft.evaluation.stats`, sets the paper's figures beside ours where the method names match, and
writes ``table1.{md,csv}``, ``table2.{md,csv}``, ``table3.{md,csv}``, ``paired.{md,csv}``,
``figure2.png``, ``report.md`` and ``report.json`` to the output directory, each atomically.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from gaft.evaluation import paper
from gaft.evaluation.stats import (
    NO_RUN,
    Evaluations,
    MethodStats,
    PairingError,
    RunInfo,
    canonical_method,
    hierarchical_bootstrap,
    load_runs,
    paired_differences,
    references,
    repetition_scores,
    run_stats,
    summarise,
)
from gaft.io import atomic_write

CI_LEVEL = 0.95


# output helpers -----------------------------------------------------------------------------------


def _csv_text(rows: Sequence[dict[str, Any]], columns: Sequence[str]) -> str:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        writer.writerow(["" if _missing(row.get(c)) else _csv_cell(row.get(c)) for c in columns])
    return buffer.getvalue()


def _csv_cell(value: Any) -> Any:
    return f"{value:.10g}" if isinstance(value, float) else value


def _missing(value: Any) -> bool:
    return value is None or (isinstance(value, float) and math.isnan(value))


def _markdown_table(header: Sequence[str], body: Iterable[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(cells) + " |" for cells in body]
    return "\n".join(lines) + "\n"


def _num(value: Any, digits: int = 4) -> str:
    return "—" if _missing(value) else f"{value:.{digits}f}"


def _pm(mean: Any, sd: Any, digits: int = 4) -> str:
    if _missing(mean):
        return "—"
    return f"{mean:.{digits}f}" if _missing(sd) else f"{mean:.{digits}f} ± {sd:.{digits}f}"


def _interval(estimate: Any, low: Any, high: Any) -> str:
    if _missing(estimate):
        return "—"
    return f"{estimate:+.4f} [{low:.4f}, {high:.4f}]"


def format_params(count: int | None) -> str:
    """Adapter parameter count as in the paper: "none", "0.05M", "2.06M"."""
    if count is None:
        return "—"
    return "none" if count == 0 else f"{count / 1e6:.2f}M"


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Path):
        return str(value)
    return value


# entries ------------------------------------------------------------------------------------------


def _order_key(method: str) -> tuple[int, str]:
    order = paper.METHOD_ORDER
    return (order.index(method), method) if method in order else (len(order), method)


def _setting_order(setting: str | None) -> tuple[int, float, str]:
    pooling = {"cls": 0, "mean": 1, "rollout": 2}
    key = paper.setting_key(setting) or ""
    if key in pooling:
        return (0, float(pooling[key]), key)
    try:
        return (1, float(key), key)
    except ValueError:
        return (2, 0.0, key)


def _entry_infos(evaluations: Evaluations) -> dict[str, list[RunInfo]]:
    return {label: evaluations.infos(label) for label in evaluations.labels()}


def _adapter_params(infos: Sequence[RunInfo], notes: list[str]) -> int | None:
    counts = sorted({int(i.summary["adapter_params"]) for i in infos if i.summary.get("adapter_params") is not None})
    if len(counts) > 1:
        notes.append(f"{infos[0].label}: run directories disagree on adapter_params ({counts}); the smallest is shown")
    return counts[0] if counts else None


# tables -------------------------------------------------------------------------------------------

TABLE1_COLUMNS = (
    "kind", "method", "name", "adapter_params", "f2_mean", "f2_sd", "sd_over", "recall_mean", "recall_sd",
    "precision_mean", "precision_sd", "within_run_sd", "n_runs", "n_repetitions", "paper_adapter_params",
    "paper_f2", "paper_recall", "paper_precision", "paper_within_run_sd",
)  # fmt: skip
TABLE2_COLUMNS = (
    "kind", "method", "name", "inner_cv_f2", "inner_cv_f2_sd", "outer_train_f2", "outer_train_f2_sd", "loso_f2",
    "loso_f2_sd", "predicted_positive_pct", "zero_recall_pct", "n_runs", "paper_inner_cv_f2",
    "paper_outer_train_f2", "paper_loso_f2",
)  # fmt: skip
TABLE3_COLUMNS = (
    "kind", "group", "factor", "setting", "method", "label", "f2_mean", "f2_sd", "sd_over", "n_runs",
    "n_repetitions", "paper_f2", "paper_f2_sd",
)  # fmt: skip
PAIRED_COLUMNS = (
    "a", "b", "name_b", "delta_f2", "low", "high", "level", "n_runs", "n_pairs", "draws", "seed",
    "paper_delta_f2", "paper_low", "paper_high", "status",
)  # fmt: skip


def _stats_by_metric(evaluations: Evaluations, metrics: Sequence[str]) -> dict[str, MethodStats]:
    return {m: summarise(evaluations, m)[1] for m in metrics}


def _reference_rows(refs: dict[str, float]) -> list[dict[str, Any]]:
    pi = refs["prevalence"]
    return [
        {
            "kind": "reference",
            "method": "stratified_random",
            "name": "Stratified random (π)",
            "f2": refs["stratified_random_f2"],
            "recall": pi,
            "precision": pi,
            "ppr": pi,
        },
        {
            "kind": "reference",
            "method": "always_hazard",
            "name": "Always hazard (5π/(4π+1))",
            "f2": refs["always_hazard_f2"],
            "recall": 1.0,
            "precision": pi,
            "ppr": 1.0,
        },
    ]


def table1(evaluations: Evaluations, labels: Sequence[str], refs: dict[str, float], notes: list[str]) -> list[dict]:
    """Rows of Table 1: trivial references, then each method's F2, recall, precision (mean ± SD of run means)."""
    stats = _stats_by_metric(evaluations, ("f2", "recall", "precision"))
    infos = _entry_infos(evaluations)
    rows: list[dict[str, Any]] = []
    for ref in _reference_rows(refs):
        known = paper.TABLE1.get(ref["method"])
        rows.append(
            {
                "kind": "reference",
                "method": ref["method"],
                "name": ref["name"],
                "f2_mean": ref["f2"],
                "recall_mean": ref["recall"],
                "precision_mean": ref["precision"],
                "paper_adapter_params": known.adapter_params if known else None,
                "paper_f2": known.f2 if known else None,
                "paper_recall": known.recall if known else None,
                "paper_precision": known.precision if known else None,
            }
        )
    for label in labels:
        f2, rec, prec = (stats[m].row(label) for m in ("f2", "recall", "precision"))
        known = paper.TABLE1.get(label)
        rows.append(
            {
                "kind": "method",
                "method": label,
                "name": paper.display_name(label),
                "adapter_params": _adapter_params(infos[label], notes),
                "f2_mean": f2["mean"],
                "f2_sd": f2["sd"],
                "sd_over": f2["sd_over"],
                "recall_mean": rec["mean"],
                "recall_sd": rec["sd"],
                "precision_mean": prec["mean"],
                "precision_sd": prec["sd"],
                "within_run_sd": f2["sd_within"],
                "n_runs": f2["n_runs"],
                "n_repetitions": f2["n_repetitions"],
                "paper_adapter_params": known.adapter_params if known else None,
                "paper_f2": known.f2 if known else None,
                "paper_recall": known.recall if known else None,
                "paper_precision": known.precision if known else None,
                "paper_within_run_sd": paper.WITHIN_RUN_SD.get(label),
            }
        )
    return rows


def table1_markdown(rows: Sequence[dict]) -> str:
    header = (
        "Method",
        "Adapter params",
        "F2",
        "Recall",
        "Precision",
        "Within-run SD",
        "Runs × reps",
        "Paper params",
        "Paper F2",
        "Paper recall",
        "Paper precision",
    )
    body = []
    for r in rows:
        runs = "—" if r["kind"] == "reference" else f"{r['n_runs']} × {r['n_repetitions']}"
        params = "—" if r["kind"] == "reference" else format_params(r.get("adapter_params"))
        body.append((
            r["name"], params, _pm(r["f2_mean"], r.get("f2_sd")), _pm(r["recall_mean"], r.get("recall_sd"), 3),
            _pm(r["precision_mean"], r.get("precision_sd"), 3), _num(r.get("within_run_sd")), runs,
            r.get("paper_adapter_params") or "—", _num(r.get("paper_f2")), _num(r.get("paper_recall"), 3),
            _num(r.get("paper_precision"), 3),
        ))  # fmt: skip
    return _markdown_table(header, body)


def table2(evaluations: Evaluations, labels: Sequence[str], refs: dict[str, float]) -> list[dict]:
    """Rows of Table 2: within-scenario fit (inner-CV, outer-train F2) vs LOSO transfer, per method."""
    metrics = ("inner_cv_f2", "outer_train_f2", "f2", "predicted_positive_rate", "zero_recall")
    stats = _stats_by_metric(evaluations, metrics)
    rows: list[dict[str, Any]] = []
    for ref in _reference_rows(refs):
        rows.append(
            {
                "kind": "reference",
                "method": ref["method"],
                "name": ref["name"],
                "loso_f2": ref["f2"],
                "predicted_positive_pct": 100.0 * ref["ppr"],
                "zero_recall_pct": 0.0 if ref["method"] == "always_hazard" else None,
                "paper_loso_f2": paper.TABLE1["stratified_random"].f2 if ref["method"] == "stratified_random" else None,
            }
        )
    for label in labels:
        s = {m: stats[m].row(label) for m in metrics}
        known = paper.TABLE2.get(label)
        rows.append(
            {
                "kind": "method",
                "method": label,
                "name": paper.display_name(label),
                "inner_cv_f2": s["inner_cv_f2"]["mean"],
                "inner_cv_f2_sd": s["inner_cv_f2"]["sd"],
                "outer_train_f2": s["outer_train_f2"]["mean"],
                "outer_train_f2_sd": s["outer_train_f2"]["sd"],
                "loso_f2": s["f2"]["mean"],
                "loso_f2_sd": s["f2"]["sd"],
                "predicted_positive_pct": 100.0 * s["predicted_positive_rate"]["mean"],
                "zero_recall_pct": 100.0 * s["zero_recall"]["mean"],
                "n_runs": s["f2"]["n_runs"],
                "paper_inner_cv_f2": known.inner_cv_f2 if known else None,
                "paper_outer_train_f2": known.outer_train_f2 if known else None,
                "paper_loso_f2": known.loso_f2 if known else getattr(paper.TABLE1.get(label), "f2", None),
            }
        )
    return rows


def table2_markdown(rows: Sequence[dict]) -> str:
    header = (
        "Method",
        "Inner-CV F2",
        "Outer-train F2",
        "LOSO F2",
        "Predicted positive %",
        "Zero-recall fold %",
        "Paper inner-CV F2",
        "Paper outer-train F2",
        "Paper LOSO F2",
    )
    body = [
        (
            r["name"],
            _num(r.get("inner_cv_f2"), 3),
            _num(r.get("outer_train_f2"), 3),
            _num(r.get("loso_f2")),
            _num(r.get("predicted_positive_pct"), 2),
            _num(r.get("zero_recall_pct"), 1),
            _num(r.get("paper_inner_cv_f2"), 3),
            _num(r.get("paper_outer_train_f2"), 3),
            _num(r.get("paper_loso_f2")),
        )
        for r in rows
    ]
    return _markdown_table(header, body)


def _table3_entries(evaluations: Evaluations) -> list[tuple[str, str, str, str]]:
    """(group, setting, method, label) of every Table 3 row: frozen pooling controls and ablations."""
    entries = []
    for label, infos in _entry_infos(evaluations).items():
        info = infos[0]
        if info.group is not None:
            entries.append((info.group, info.setting, info.method, label))
        elif info.method.startswith("frozen_"):
            pooling = info.summary.get("pooling") or info.method.removeprefix("frozen_")
            entries.append(("pooling", str(pooling), info.method, label))
    groups = list(paper.GROUP_NAMES)

    def key(entry: tuple[str, str, str, str]) -> tuple:
        group, setting, method, _ = entry
        rank = groups.index(group) if group in groups else len(groups)
        return (rank, group, _setting_order(setting), _order_key(method))

    return sorted(entries, key=key)


def table3(evaluations: Evaluations, refs: dict[str, float]) -> list[dict]:
    """Rows of Table 3: frozen pooling control and the ablations (from summaries' group/setting)."""
    stats = summarise(evaluations, "f2")[1]
    rows: list[dict[str, Any]] = []
    for group, setting, method, label in _table3_entries(evaluations):
        s = stats.row(label)
        known = paper.table3_value(method, group, setting)
        rows.append(
            {
                "kind": "entry",
                "group": group,
                "factor": paper.GROUP_NAMES.get(group, group),
                "setting": setting,
                "method": method,
                "label": label,
                "f2_mean": s["mean"],
                "f2_sd": s["sd"],
                "sd_over": s["sd_over"],
                "n_runs": s["n_runs"],
                "n_repetitions": s["n_repetitions"],
                "paper_f2": known[0] if known else None,
                "paper_f2_sd": known[1] if known else None,
            }
        )
    for ref in _reference_rows(refs):
        rows.append({"kind": "reference", "factor": ref["name"], "method": ref["method"], "f2_mean": ref["f2"]})
    return rows


def table3_markdown(rows: Sequence[dict]) -> str:
    header = ("Factor", "Setting", "Method", "F2", "SD over", "Runs × reps", "Paper F2")
    body = []
    for r in rows:
        if r["kind"] == "reference":
            body.append((r["factor"], "—", "—", _num(r["f2_mean"]), "—", "—", "—"))
            continue
        body.append((
            r["factor"], str(r["setting"]), paper.display_name(r["method"]), _pm(r["f2_mean"], r["f2_sd"]),
            r["sd_over"], f"{r['n_runs']} × {r['n_repetitions']}", _pm(r.get("paper_f2"), r.get("paper_f2_sd")),
        ))  # fmt: skip
    return _markdown_table(header, body)


def paired_table(
    evaluations: Evaluations,
    reference: str,
    labels: Sequence[str],
    draws: int,
    seed: int,
    notes: list[str],
    progress: Callable[[], None] | None = None,
) -> list[dict]:
    """Paired ΔF2 of ``reference`` vs every other entry of ``labels``, with hierarchical-bootstrap intervals."""
    rows: list[dict[str, Any]] = []
    for other in labels:
        if other == reference:
            continue
        known = paper.PAIRED_DELTA_F2.get((reference, other))
        row: dict[str, Any] = {
            "a": reference,
            "b": other,
            "name_b": paper.display_name(other),
            "level": CI_LEVEL,
            "draws": draws,
            "seed": seed,
            "paper_delta_f2": known[0] if known else None,
            "paper_low": known[1] if known else None,
            "paper_high": known[2] if known else None,
        }
        try:
            pairs = paired_differences(evaluations, reference, other, "f2")
        except PairingError as err:
            notes.append(f"paired ΔF2 {reference} vs {other} not computed: {err}")
            row["status"] = f"not paired: {err}"
            rows.append(row)
            continue
        result = hierarchical_bootstrap(pairs.delta, pairs.run, draws=draws, seed=seed, level=CI_LEVEL)
        row.update(
            delta_f2=result.estimate,
            low=result.low,
            high=result.high,
            n_runs=result.n_runs,
            n_pairs=result.n_values,
            status="ok",
        )
        rows.append(row)
        if progress is not None:
            progress()
    return rows


def paired_markdown(rows: Sequence[dict], reference: str) -> str:
    header = (f"{paper.display_name(reference)} vs", "ΔF2 [95% CI]", "Runs", "Paired evaluations", "Paper ΔF2 [95% CI]")
    body = []
    for r in rows:
        ours = _interval(r.get("delta_f2"), r.get("low"), r.get("high")) if r["status"] == "ok" else "not paired"
        paper_text = _interval(r.get("paper_delta_f2"), r.get("paper_low"), r.get("paper_high"))
        body.append((r["name_b"], ours, str(r.get("n_runs", "—")), str(r.get("n_pairs", "—")), paper_text))
    return _markdown_table(header, body)


# figure -------------------------------------------------------------------------------------------


def figure2(
    evaluations: Evaluations,
    labels: Sequence[str],
    paired: Sequence[dict],
    refs: dict[str, float],
    reference: str,
    seed: int,
) -> bytes:
    """Figure 2 as PNG bytes: left, F2 per repetition, run and method; right, paired ΔF2 with intervals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    scores = repetition_scores(evaluations, "f2")
    runs = run_stats(scores)
    methods = summarise(evaluations, "f2")[1]
    rng = np.random.default_rng(seed)
    colours = plt.get_cmap("tab10")

    fig, (left, right) = plt.subplots(
        1, 2, figsize=(13.5, 5.4), gridspec_kw={"width_ratios": [1.75, 1.0]}, constrained_layout=True
    )
    for x, label in enumerate(labels):
        colour = colours(x % 10)
        run_ids = runs.run[runs.label == label]  # [r]
        runless = bool((run_ids == NO_RUN).all())
        # runs side by side left of centre, the method's summary marker to their right
        offsets = np.zeros(1) if runless else np.linspace(-0.36, 0.18, run_ids.size) if run_ids.size > 1 else [-0.08]
        for offset, run in zip(offsets, run_ids):
            mine = (scores.label == label) & (scores.run == run)
            points = scores.score[mine]  # [reps]
            jitter = rng.uniform(-0.025, 0.025, points.size)
            left.scatter(x + offset + jitter, points, s=8, color=colour, alpha=0.3, linewidths=0, zorder=1)
            if not runless:
                i = int(np.flatnonzero((runs.label == label) & (runs.run == run))[0])
                left.errorbar(
                    x + offset,
                    runs.mean[i],
                    yerr=_finite(runs.sd[i]),
                    fmt="o",
                    ms=5.5,
                    color=colour,
                    mec="white",
                    mew=0.6,
                    elinewidth=1.2,
                    capsize=0,
                    zorder=3,
                )
        m = methods.row(label)
        left.errorbar(
            x + 0.33 if not runless else x + 0.22,
            m["mean"],
            yerr=_finite(m["sd"]),
            fmt="D" if runless else "s",
            ms=7,
            color="black",
            elinewidth=1.6,
            capsize=4,
            zorder=4,
        )
    pi_line = left.axhline(refs["stratified_random_f2"], color="0.35", ls="--", lw=1.1, zorder=0)
    always_line = left.axhline(refs["always_hazard_f2"], color="tab:red", ls=":", lw=1.3, zorder=0)
    left.set_xticks(range(len(labels)), [_two_lines(paper.SHORT_NAMES.get(lab, lab)) for lab in labels])
    left.set_xlim(-0.6, len(labels) - 0.4)
    left.set_ylabel("LOSO $F_2$")
    left.set_title("Repeated-LOSO $F_2$")
    left.grid(axis="y", alpha=0.3)
    handles = [
        Line2D([], [], ls="", marker="o", color="0.5", alpha=0.35, ms=4, label="repetition (mean of directions)"),
        Line2D([], [], ls="-", marker="o", color="0.4", ms=6, label="run mean ± SD"),
        Line2D([], [], ls="-", marker="s", color="black", ms=6, label="method: mean ± SD of run means"),
        Line2D([], [], ls="-", marker="D", color="black", ms=6, label="no runs: mean ± SD of repetitions"),
        Line2D(
            [],
            [],
            ls=pi_line.get_linestyle(),
            color=pi_line.get_color(),
            label=f"stratified random ({refs['stratified_random_f2']:.3f})",
        ),
        Line2D(
            [],
            [],
            ls=always_line.get_linestyle(),
            color=always_line.get_color(),
            label=f"always hazard ({refs['always_hazard_f2']:.3f})",
        ),
    ]
    left.legend(handles=handles, loc="upper left", fontsize=8, framealpha=0.9)
    top = np.nanmax([*scores.score, refs["always_hazard_f2"]])
    left.set_ylim(min(0.0, np.nanmin(scores.score)) - 0.02, top * 1.12 + 0.12)  # headroom for the legend

    short_ref = paper.SHORT_NAMES.get(reference, reference)
    if paired:
        y = np.arange(len(paired))[::-1]  # first comparison on top
        with_paper = False
        for yi, r in zip(y, paired):
            if r["status"] != "ok":
                right.text(0.0, yi, "  not paired (see notes)", ha="left", va="center", fontsize=9, color="0.4")
                continue
            c = colours(list(labels).index(r["b"]) % 10) if r["b"] in labels else "0.3"
            xerr = [[r["delta_f2"] - r["low"]], [r["high"] - r["delta_f2"]]]
            right.errorbar(r["delta_f2"], yi, xerr=xerr, fmt="o", color=c, ms=7, capsize=4, elinewidth=1.6, zorder=3)
            if r.get("paper_delta_f2") is not None:
                with_paper = True
                p_err = [[r["paper_delta_f2"] - r["paper_low"]], [r["paper_high"] - r["paper_delta_f2"]]]
                right.errorbar(
                    r["paper_delta_f2"],
                    yi - 0.22,
                    xerr=p_err,
                    fmt="o",
                    mfc="white",
                    color="0.55",
                    ms=5,
                    capsize=2,
                    elinewidth=1.0,
                    zorder=2,
                )
        right.axvline(0.0, color="0.3", lw=1.0, zorder=0)
        right.set_yticks(y, [f"vs {_two_lines(paper.SHORT_NAMES.get(r['b'], r['b']))}" for r in paired])
        right.set_ylim(-0.7, len(paired) - 0.3)
        handles = [Line2D([], [], ls="-", marker="o", color="0.2", label="ours, 95% CI")]
        if with_paper:
            handles.append(Line2D([], [], ls="-", marker="o", mfc="white", color="0.55", label="paper, 95% CI"))
        right.legend(handles=handles, loc="lower right", fontsize=8, framealpha=0.9)
        right.grid(axis="x", alpha=0.3)
    else:
        right.text(
            0.5, 0.5, f"no paired comparison\nwith {short_ref}", ha="center", va="center", transform=right.transAxes
        )
        right.set_yticks([])
    right.set_xlabel(f"$\\Delta F_2$ = {short_ref} − other")
    right.set_title(f"Paired $\\Delta F_2$ of {short_ref}\n(hierarchical bootstrap, {CI_LEVEL:.0%} CI)")

    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=150)
    plt.close(fig)
    return buffer.getvalue()


def _two_lines(name: str) -> str:
    """Break a long tick label at its first space so that neighbouring labels do not collide."""
    return name.replace(" ", "\n", 1) if len(name) > 9 else name


def _finite(value: float) -> float:
    return 0.0 if _missing(value) else float(value)


# the report ---------------------------------------------------------------------------------------


def _collect_notes(evaluations: Evaluations) -> list[str]:
    """Notes of the summaries, each once, with the entries that carry it and in how many run directories."""
    holders: dict[str, list[str]] = {}
    for info in evaluations.runs:
        for note in info.summary.get("notes") or []:
            holders.setdefault(str(note), []).append(info.label)
    out = []
    for note, labels in holders.items():
        where = "; ".join(sorted(set(labels)))
        out.append(f"{note} ({where}: {len(labels)} run director{'y' if len(labels) == 1 else 'ies'})")
    return out


def _protocol_text(evaluations: Evaluations, notes: list[str]) -> str:
    protocols = {json.dumps(i.summary["protocol"], sort_keys=True) for i in evaluations.runs}
    if len(protocols) > 1:
        notes.append(f"run directories use {len(protocols)} different protocols; pairing needs identical splits")
    proto = evaluations.runs[0].summary["protocol"]
    parts = [f"{k} {proto[k]}" for k in ("seed", "repetitions", "folds", "beta", "normal_split_by") if k in proto]
    if "scenarios" in proto:
        parts.append("scenarios " + ", ".join(map(str, proto["scenarios"])))
    return "; ".join(parts)


def _check_references(evaluations: Evaluations, notes: list[str]) -> dict[str, float]:
    refs = references(evaluations.runs)
    values = {round(float(i.summary["references"]["prevalence"]), 9) for i in evaluations.runs}
    if len(values) > 1:
        notes.append(f"test prevalence differs between run directories ({sorted(values)}); references show the mean")
    return refs


def _report_markdown(
    evaluations: Evaluations,
    tables: dict[str, str],
    refs: dict[str, float],
    reference: str,
    draws: int,
    seed: int,
    protocol: str,
    summary_notes: list[str],
    report_notes: list[str],
) -> str:
    infos = _entry_infos(evaluations)
    lines = ["# GAFT study report", ""]
    lines.append(
        f"Built from {len(evaluations.runs)} run directories ({len(evaluations)} evaluations). Protocol: {protocol}."
    )
    lines.append("")
    lines.append(
        "Each repetition's score is the mean over its LOSO directions; a run is summarised by the mean and SD "
        "over its repetitions, a method by the mean ± SD of its run means (methods without Stage-1 runs, such "
        "as the frozen backbone: mean ± SD over repetitions). Paired ΔF2 match evaluations on (run, repetition, "
        f"direction); intervals are {CI_LEVEL:.0%} percentile intervals of a hierarchical bootstrap (runs, then "
        f"each run's paired evaluations, resampled with replacement) with {draws} draws, seed {seed}, "
        f"reference method {paper.display_name(reference)} (`{reference}`)."
    )
    lines.append("")
    pi = refs["prevalence"]
    lines.append(
        f"Trivial references at test prevalence π = {pi:.4f}: stratified random F2 = π = "
        f"{refs['stratified_random_f2']:.4f} (the paper's chance line); always hazard F2 = 5π/(4π+1) = "
        f"{refs['always_hazard_f2']:.4f}. A method is only useful where it beats both."
    )
    lines.append("")
    lines.append(
        "Runs × repetitions per entry: "
        + ", ".join(
            f"`{label}` {len(v)} × {int(np.min([_count_reps(evaluations, label, i.run) for i in v]))}"
            for label, v in infos.items()
        )
        + "."
    )
    lines.append("")
    lines += ["## Table 1: LOSO hazard identification", "", tables["table1"], ""]
    lines += ["## Table 2: within-scenario fit vs cross-scenario transfer", "", tables["table2"]]
    lo, hi = paper.TABLE2_RANGES["predicted_positive_pct"]
    zlo, zhi = paper.TABLE2_RANGES["zero_recall_pct"]
    lines += [
        f"The paper reports, over its supervised PEFT methods, predicted-positive rates of {lo}–{hi}% and "
        f"zero recall in {zlo}–{zhi}% of evaluation folds.",
        "",
    ]
    lines += ["## Table 3: pooling control and ablations", "", tables["table3"], ""]
    lines += ["## Paired ΔF2", "", tables["paired"], ""]
    lines += ["## Figure 2", "", "![Figure 2: repeated-LOSO F2 and paired ΔF2](figure2.png)", ""]
    lines.append(
        "Left: a faint point is one repetition (mean over directions); a coloured circle and bar, one run's mean ± "
        "SD over repetitions; a black square and bar, the mean ± SD of run means (diamond: a method without "
        "runs, mean ± SD over its repetitions). Dashed: stratified random; dotted: always hazard. Right: paired "
        f"ΔF2 of {paper.display_name(reference)} vs each method with {CI_LEVEL:.0%} intervals; hollow grey: the "
        "paper's."
    )
    lines.append("")
    if summary_notes or report_notes:
        lines += ["## Notes", ""]
        lines += [f"- {n}" for n in summary_notes]
        lines += [f"- {n}" for n in report_notes]
        lines.append("")
    lines += ["## Run directories", ""]
    body = [
        (f"`{i.label}`", "—" if i.run == NO_RUN else str(i.run), f"`{i.path}`") for label in infos for i in infos[label]
    ]
    lines.append(_markdown_table(("Entry", "Run", "Directory"), body))
    return "\n".join(lines)


def _count_reps(evaluations: Evaluations, label: str, run: int) -> int:
    mask = (evaluations.label == label) & (evaluations.run == run)
    return int(np.unique(evaluations.repetition[mask]).size)


def build_report(
    run_dirs: Sequence[str | Path] | str | Path,
    out_dir: str | Path,
    reference: str = "gaft_qkv_mlp",
    draws: int = 10_000,
    seed: int = 0,
    progress: bool = False,
) -> dict[str, Any]:
    """Build the study report from run directories (or folders of them) into ``out_dir``.

    Args:
        run_dirs: run directories (with summary.json and results.csv) or folders searched for them.
        out_dir: where the tables, figure and report.md are written (atomically).
        reference: the method every other Table 1 method is compared with in paired ΔF2.
        draws: hierarchical-bootstrap draws per comparison.
        seed: seed of the bootstrap and of the figure's jitter.
        progress: show a progress bar over the bootstrap comparisons.

    Returns:
        JSON-ready dict with keys table1, table2, table3, paired (lists of row dicts), notes, files
        (name → path), reference, draws, seed; also written as report.json.
    """
    if isinstance(run_dirs, str | Path):
        run_dirs = [run_dirs]
    if draws < 1:
        raise ValueError(f"draws must be at least 1, got {draws}")
    reference = canonical_method(reference)
    out = Path(out_dir)
    evaluations = load_runs(run_dirs)
    report_notes: list[str] = []
    summary_notes = _collect_notes(evaluations)
    protocol = _protocol_text(evaluations, report_notes)
    refs = _check_references(evaluations, report_notes)

    infos = _entry_infos(evaluations)
    table1_labels = sorted(
        (lab for lab, v in infos.items() if v[0].table == "table1" and v[0].group is None), key=_order_key
    )
    rows1 = table1(evaluations, table1_labels, refs, report_notes)
    rows2 = table2(evaluations, table1_labels, refs)
    rows3 = table3(evaluations, refs)

    if reference in infos:
        others = [lab for lab in table1_labels if lab != reference]
        if progress:
            from rich.progress import Progress

            with Progress(transient=True) as bar:
                task = bar.add_task(f"bootstrap ({draws} draws)", total=len(others))
                paired = paired_table(
                    evaluations, reference, table1_labels, draws, seed, report_notes, progress=lambda: bar.advance(task)
                )
        else:
            paired = paired_table(evaluations, reference, table1_labels, draws, seed, report_notes)
    else:
        paired = []
        report_notes.append(f"reference method {reference!r} is not among the runs; no paired ΔF2 computed")

    markdown = {
        "table1": table1_markdown(rows1),
        "table2": table2_markdown(rows2),
        "table3": table3_markdown(rows3),
        "paired": paired_markdown(paired, reference),
    }
    png = figure2(evaluations, table1_labels, paired, refs, reference, seed)
    files: dict[str, Path] = {}
    for name, columns, rows in (
        ("table1", TABLE1_COLUMNS, rows1),
        ("table2", TABLE2_COLUMNS, rows2),
        ("table3", TABLE3_COLUMNS, rows3),
        ("paired", PAIRED_COLUMNS, paired),
    ):
        files[f"{name}.md"] = out / f"{name}.md"
        atomic_write(files[f"{name}.md"], markdown[name])
        files[f"{name}.csv"] = out / f"{name}.csv"
        atomic_write(files[f"{name}.csv"], _csv_text(rows, columns))
    files["figure2.png"] = out / "figure2.png"
    atomic_write(files["figure2.png"], png)
    files["report.md"] = out / "report.md"
    atomic_write(
        files["report.md"],
        _report_markdown(evaluations, markdown, refs, reference, draws, seed, protocol, summary_notes, report_notes),
    )
    files["report.json"] = out / "report.json"
    result = {
        "reference": reference,
        "draws": draws,
        "seed": seed,
        "references": refs,
        "table1": rows1,
        "table2": rows2,
        "table3": rows3,
        "paired": paired,
        "notes": summary_notes + report_notes,
        "run_dirs": [str(i.path) for i in evaluations.runs],
        "files": {k: str(v) for k, v in files.items()},
    }
    result = _jsonable(result)
    atomic_write(files["report.json"], json.dumps(result, indent=2, allow_nan=False) + "\n")
    return result
