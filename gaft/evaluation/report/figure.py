"""Figure 2 of the report as PNG (docs/method.md §11): repeated-LOSO F2 per repetition, run and method; paired ΔF2."""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence

import numpy as np

from gaft.evaluation import paper
from gaft.evaluation.evaluations import NO_RUN, Evaluations
from gaft.evaluation.report.cells import missing
from gaft.evaluation.report.tables import CI_LEVEL
from gaft.evaluation.stats import method_stats, repetition_scores, run_stats


def figure2(
    evaluations: Evaluations,
    labels: Sequence[str],
    paired: Sequence[dict],
    refs: dict[str, float],
    reference: str,
    seed: int,
    backbones: Mapping[str, str] | None = None,
) -> bytes:
    """Figure 2 as PNG bytes: left, F2 per repetition, run and method; right, paired ΔF2 with intervals.

    ``backbones`` (entry → backbone text) labels a frozen backbone (an entry without Stage 1 runs) that is not
    DINOv2 for what it is.
    """

    runless = {label for label, infos in evaluations.entries().items() if all(i.run == NO_RUN for i in infos)}

    def short(label: str) -> str:
        return paper.short_name(label, (backbones or {}).get(label, paper.DINOV2), label in runless)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(
        1, 2, figsize=(13.5, 5.4), gridspec_kw={"width_ratios": [1.75, 1.0]}, constrained_layout=True
    )
    scores = repetition_scores(evaluations, "f2")
    _draw_scores(left, scores, labels, np.random.default_rng(seed))
    _score_axes(left, scores, labels, refs, short)
    _draw_paired(right, paired, labels, short(reference), short)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=150)
    plt.close(fig)
    return buffer.getvalue()


def _draw_scores(left, scores, labels: Sequence[str], rng: np.random.Generator) -> None:
    """Left panel: every repetition's F2 (jittered), each run's mean ± SD and each method's summary marker."""
    import matplotlib.pyplot as plt

    runs = run_stats(scores)
    methods = method_stats(runs)
    colours = plt.get_cmap("tab10")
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


def _score_axes(left, scores, labels: Sequence[str], refs: dict[str, float], short) -> None:
    """Left panel: the trivial references as lines, ticks, labels and the legend."""
    from matplotlib.lines import Line2D

    pi_line = left.axhline(refs["stratified_random_f2"], color="0.35", ls="--", lw=1.1, zorder=0)
    always_line = left.axhline(refs["always_hazard_f2"], color="tab:red", ls=":", lw=1.3, zorder=0)
    left.set_xticks(range(len(labels)), [_two_lines(short(lab)) for lab in labels])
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



def _draw_paired(right, paired: Sequence[dict], labels: Sequence[str], short_ref: str, short) -> None:
    """Right panel: paired ΔF2 of the reference against each other entry, ours and the paper's, with intervals."""
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    colours = plt.get_cmap("tab10")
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
        right.set_yticks(y, [f"vs {_two_lines(short(r['b']))}" for r in paired])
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


def _two_lines(name: str) -> str:
    """Break a long tick label at its first space (and a qualifier in brackets onto its own line)."""
    name, bracket, rest = name.partition(" (")
    name = name.replace(" ", "\n", 1) if len(name) > 9 else name
    if not bracket:
        return name
    qualifier = rest.replace(", ", ",\n")
    return f"{name}\n({qualifier}"


def _finite(value: float) -> float:
    # an SD undefined for too few repetitions or runs (NaN) is drawn as a bar of length zero
    return 0.0 if missing(value) else float(value)
