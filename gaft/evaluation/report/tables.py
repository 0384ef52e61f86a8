"""Rows of the paper's Tables 1-3 and their Markdown (docs/method.md §11).

Every table is a list of row dicts (the CSV's columns, :data:`TABLE1_COLUMNS` and so on) with the paper's
figures beside ours where the method names match; ``*_markdown`` renders the rows for report.md.
``backbones`` (entry → what its backbone is, :class:`gaft.evaluation.provenance.Backbone` ``text``) names
a frozen backbone that is not DINOv2 for what it is ("Frozen tiny ViT, random init").
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from gaft.evaluation import paper
from gaft.evaluation.evaluations import NO_RUN, Evaluations, RunInfo
from gaft.evaluation.report.cells import DASH, format_params, markdown_table, missing, num, pm
from gaft.evaluation.stats import MethodStats, run_and_method_stats

CI_LEVEL = 0.95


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


def entry_name(label: str, backbones: Mapping[str, str] | None = None) -> str:
    """The name a table shows for an entry: the paper's, with the backbone said where it is not DINOv2."""
    return paper.display_name(label, (backbones or {}).get(label, paper.DINOV2))


def table1_labels(evaluations: Evaluations) -> list[str]:
    """The entries of Table 1 (methods outside ablations and pooling controls), in the paper's order."""
    entries = evaluations.entries()
    return sorted((lab for lab, v in entries.items() if v[0].table == "table1" and v[0].group is None), key=_order_key)


def _adapter_params(infos: Sequence[RunInfo], notes: list[str]) -> int | None:
    counts = sorted({int(i.summary["adapter_params"]) for i in infos if i.summary.get("adapter_params") is not None})
    if len(counts) > 1:
        notes.append(f"{infos[0].label}: run directories disagree on adapter_params ({counts}); the smallest is shown")
    return counts[0] if counts else None


# tables -------------------------------------------------------------------------------------------

TABLE1_COLUMNS = (
    "kind", "method", "name", "adapter_params", "f2_mean", "f2_sd", "sd_over", "recall_mean", "recall_sd",
    "precision_mean", "precision_sd", "within_run_sd", "n_runs", "n_repetitions", "paper_adapter_params",
    "paper_f2", "paper_recall", "paper_precision", "paper_within_run_sd", "best_run_f2", "best_run",
    "paper_best_run_f2",
)  # fmt: skip
TABLE2_COLUMNS = (
    "kind", "method", "name", "inner_cv_f2", "inner_cv_f2_sd", "outer_train_f2", "outer_train_f2_sd", "loso_f2",
    "loso_f2_sd", "predicted_positive_pct", "zero_recall_pct", "n_runs", "paper_inner_cv_f2",
    "paper_outer_train_f2", "paper_loso_f2",
)  # fmt: skip
TABLE3_COLUMNS = (
    "kind", "group", "factor", "setting", "method", "label", "f2_mean", "f2_sd", "sd_over", "n_runs",
    "n_repetitions", "paper_f2", "paper_f2_sd", "lora_scale",
)  # fmt: skip
def stats_by_metric(evaluations: Evaluations, metrics: Sequence[str]) -> dict[str, MethodStats]:
    return {m: run_and_method_stats(evaluations, m)[1] for m in metrics}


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


def _best_runs(evaluations: Evaluations) -> dict[str, tuple[int, float]]:
    """Entry → (run, mean F2 over its repetitions) of its best Stage 1 run; entries without runs are absent."""
    runs = run_and_method_stats(evaluations, "f2")[0]
    best: dict[str, tuple[int, float]] = {}
    for label, run, mean in zip(runs.label, runs.run, runs.mean):
        if run == NO_RUN or not np.isfinite(mean):
            continue
        if str(label) not in best or mean > best[str(label)][1]:
            best[str(label)] = (int(run), float(mean))
    return best


def table1(evaluations: Evaluations, labels: Sequence[str], refs: dict[str, float], notes: list[str],
           backbones: Mapping[str, str] | None = None) -> list[dict]:
    """Rows of Table 1: trivial references, then each method's F2, recall, precision (mean ± SD of run means).

    ``best_run_f2`` is the best single run's mean F2 (``best_run`` its index), as the paper quotes one.
    """
    stats = stats_by_metric(evaluations, ("f2", "recall", "precision"))
    best = _best_runs(evaluations)
    infos = evaluations.entries()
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
                "name": entry_name(label, backbones),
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
                "best_run_f2": best[label][1] if label in best else None,
                "best_run": best[label][0] if label in best else None,
                "paper_best_run_f2": paper.BEST_RUN_F2.get(label),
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
        "Best run F2",
        "Runs × reps",
        "Paper params",
        "Paper F2",
        "Paper recall",
        "Paper precision",
        "Paper best run F2",
    )
    body = []
    for r in rows:
        runs = "—" if r["kind"] == "reference" else f"{r['n_runs']} × {r['n_repetitions']}"
        params = "—" if r["kind"] == "reference" else format_params(r.get("adapter_params"))
        best = DASH if missing(r.get("best_run_f2")) else f"{r['best_run_f2']:.4f} (run {r['best_run']})"
        body.append((
            r["name"], params, pm(r["f2_mean"], r.get("f2_sd")), pm(r["recall_mean"], r.get("recall_sd"), 3),
            pm(r["precision_mean"], r.get("precision_sd"), 3), num(r.get("within_run_sd")), best, runs,
            r.get("paper_adapter_params") or "—", num(r.get("paper_f2")), num(r.get("paper_recall"), 3),
            num(r.get("paper_precision"), 3), num(r.get("paper_best_run_f2"), 3),
        ))  # fmt: skip
    return markdown_table(header, body)


def table2(evaluations: Evaluations, labels: Sequence[str], refs: dict[str, float],
           backbones: Mapping[str, str] | None = None) -> list[dict]:
    """Rows of Table 2: within-scenario fit (inner-CV, outer-train F2) vs LOSO transfer, per method."""
    metrics = ("inner_cv_f2", "outer_train_f2", "f2", "predicted_positive_rate", "zero_recall")
    stats = stats_by_metric(evaluations, metrics)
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
                "name": entry_name(label, backbones),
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
            num(r.get("inner_cv_f2"), 3),
            num(r.get("outer_train_f2"), 3),
            num(r.get("loso_f2")),
            num(r.get("predicted_positive_pct"), 2),
            num(r.get("zero_recall_pct"), 1),
            num(r.get("paper_inner_cv_f2"), 3),
            num(r.get("paper_outer_train_f2"), 3),
            num(r.get("paper_loso_f2")),
        )
        for r in rows
    ]
    return markdown_table(header, body)


def _table3_entries(evaluations: Evaluations) -> list[tuple[str, str, str, str]]:
    """(group, setting, method, label) of every Table 3 row: frozen pooling controls and ablations."""
    entries = []
    for label, infos in evaluations.entries().items():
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


def table3(evaluations: Evaluations, refs: dict[str, float], backbones: Mapping[str, str] | None = None,
           lora_scales: Mapping[str, float | None] | None = None) -> list[dict]:
    """Rows of Table 3: frozen pooling control and the ablations (from summaries' group/setting).

    ``lora_scales`` (entry → the factor in front of B A, :func:`gaft.evaluation.provenance.lora_scale`) fills
    ``lora_scale``: it shows that the rank rows keep one scale and what the α-reading rows change.
    """
    stats = run_and_method_stats(evaluations, "f2")[1]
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
                "name": paper.display_name(method, (backbones or {}).get(label, paper.DINOV2)),
                "f2_mean": s["mean"],
                "f2_sd": s["sd"],
                "sd_over": s["sd_over"],
                "n_runs": s["n_runs"],
                "n_repetitions": s["n_repetitions"],
                "paper_f2": known[0] if known else None,
                "paper_f2_sd": known[1] if known else None,
                "lora_scale": (lora_scales or {}).get(label),
            }
        )
    for ref in _reference_rows(refs):
        rows.append({"kind": "reference", "factor": ref["name"], "method": ref["method"], "f2_mean": ref["f2"]})
    return rows


def table3_markdown(rows: Sequence[dict]) -> str:
    header = ("Factor", "Setting", "Method", "F2", "SD over", "Runs × reps", "LoRA scale", "Paper F2")
    body = []
    for r in rows:
        if r["kind"] == "reference":
            body.append((r["factor"], "—", "—", num(r["f2_mean"]), "—", "—", "—", "—"))
            continue
        scale = DASH if missing(r.get("lora_scale")) else f"{r['lora_scale']:.3g}"
        body.append((
            r["factor"], str(r["setting"]), r.get("name") or paper.display_name(r["method"]),
            pm(r["f2_mean"], r["f2_sd"]), r["sd_over"], f"{r['n_runs']} × {r['n_repetitions']}", scale,
            pm(r.get("paper_f2"), r.get("paper_f2_sd")),
        ))  # fmt: skip
    text = markdown_table(header, body)
    if {r.get("group") for r in rows} & {"rank", "alpha"}:
        text += "\n" + _lora_scale_note(rows) + "\n"
    return text


def _lora_scale_note(rows: Sequence[dict]) -> str:
    """What the LoRA scale column means, and whether the rank rows held it fixed (docs/method.md §14 D7.1)."""
    rank = {r["lora_scale"] for r in rows if r.get("group") == "rank" and not missing(r.get("lora_scale"))}
    if len(rank) == 1:
        held = (f"The rank rows keep one scale ({next(iter(rank)):.3g}) at every r; under the ratio reading it "
                "would change with r (α/8 = 0.0625, α/16 = 0.0312, α/32 = 0.0156 for α = 0.5), so a ratio-reading "
                "rank ablation changes the step size together with the rank.")
    elif rank:
        held = ("The rank rows' scale changes with r (the ratio reading): they vary the step size together with "
                "the rank.")
    else:
        held = "Under the ratio reading the scale changes with r, so a rank ablation would change the step size too."
    return ("LoRA scale: the factor in front of B·A. The paper's \"r = 32, α = 0.5\" reads as an absolute scale "
            "0.5 (`alpha_mode: absolute`, gaft's default) or as Hu et al.'s α/r = 0.0156 (`alpha_mode: ratio`, the "
            f"\"LoRA α reading\" rows). {held} See docs/method.md §14 D7.1.")
