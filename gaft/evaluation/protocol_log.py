"""What the repeated-LOSO protocol shows while it runs: a progress bar and TensorBoard logs.

Per repetition: its F2 and the running mean, recall, precision, inner-CV and outer-train F2; the first
repetition's PR curve of every held-out scenario; the settings and final metrics as hparams.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from gaft.evaluation.chunk import ChunkOutput


def progress_bar(enabled: bool, total: int, done: int):
    if not enabled:
        return None
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    bar = Progress(
        TextColumn("LOSO repetitions"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(), transient=False
    )
    bar.start()
    return bar, bar.add_task("loso", total=total, completed=done)


def tensorboard_writer(out: Path):
    from torch.utils.tensorboard import SummaryWriter

    return SummaryWriter(log_dir=str(out / "tensorboard"))


def log_chunk(writer, rows, new_rows, result: ChunkOutput, scenarios: list[str]) -> None:
    reps = sorted({r["repetition"] for r in new_rows})
    by_rep: dict[int, list[float]] = {}
    for row in rows:
        by_rep.setdefault(row["repetition"], []).append(row["f2"])
    for rep in reps:
        score = float(np.mean(by_rep[rep]))
        running = float(np.mean([np.mean(by_rep[r]) for r in by_rep if r <= rep]))
        writer.add_scalar("loso/f2", score, rep)
        writer.add_scalar("loso/f2_running_mean", running, rep)
        for name in ("recall", "precision", "inner_cv_f2", "outer_train_f2"):
            values = [r[name] for r in new_rows if r["repetition"] == rep]
            writer.add_scalar(f"loso/{name}", float(np.mean(values)), rep)
    if 0 in reps:
        for direction, name in enumerate(scenarios):
            if (0, direction) not in result.test_scores:  # evaluated by an earlier, interrupted run
                continue
            labels, scores = result.test_scores[(0, direction)]
            probs = 1.0 / (1.0 + np.exp(-scores))
            writer.add_pr_curve(f"loso/test_pr_heldout_{name}", labels.astype(int), probs, global_step=0)
    writer.flush()


def log_hparams(writer, settings: Mapping[str, Any], summary: Mapping[str, Any]) -> None:
    flat = {k: v for k, v in settings.items() if isinstance(v, (int, float, str, bool))}
    flat.update({f"probe.{k}": v for k, v in settings["probe"].items() if isinstance(v, (int, float, str, bool))})
    flat["repetitions"] = summary["protocol"]["repetitions"]
    metrics = {f"hparam/{k}": v["mean"] for k, v in summary["metrics"].items() if v["mean"] is not None}
    if metrics:
        writer.add_hparams(flat, metrics, run_name="hparams")
