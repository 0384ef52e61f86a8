"""``build_report`` and ``gaft report`` on a fixture study with known numbers (tests/report_fixtures.py)."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
from report_fixtures import EVIDENCE, LEAKAGE_NOTE, PREVALENCE, build_demo_study, build_study, write_run

from gaft.cli import main
from gaft.evaluation.report import build_report

REP_SD = math.sqrt(0.002 / 3)  # SD (ddof 1) of the fixture's repetition offsets -0.03, -0.01, 0.01, 0.03


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    root = tmp_path_factory.mktemp("study")
    build_study(root / "runs")
    result = build_report([root / "runs"], root / "out", draws=2000, seed=0)
    return root / "out", result


def _csv(path):
    with path.open(newline="") as handle:
        return list(csv.DictReader(handle))


def _row(rows, **match):
    hits = [r for r in rows if all(r[k] == v for k, v in match.items())]
    assert len(hits) == 1, (match, rows)
    return hits[0]


def test_table1_cells(report):
    out, _ = report
    rows = _csv(out / "table1.csv")
    assert [r["method"] for r in rows] == [
        "stratified_random", "always_hazard", "frozen_rollout", "sup_lora_qkv_mlp", "vpt_deep", "gaft_qkv",
        "gaft_qkv_mlp",
    ]  # fmt: skip
    gaft = _row(rows, method="gaft_qkv_mlp")
    assert float(gaft["f2_mean"]) == pytest.approx(0.35)  # run means 0.30, 0.35, 0.40
    assert float(gaft["f2_sd"]) == pytest.approx(0.05)
    assert gaft["sd_over"] == "runs"
    assert float(gaft["within_run_sd"]) == pytest.approx(REP_SD, rel=1e-5)
    assert float(gaft["recall_mean"]) == pytest.approx(0.36) and float(gaft["precision_mean"]) == pytest.approx(0.75)
    assert (gaft["n_runs"], gaft["n_repetitions"], gaft["adapter_params"]) == ("3", "4", "2064384")
    assert (float(gaft["paper_f2"]), float(gaft["paper_within_run_sd"])) == (0.3757, 0.0536)
    frozen = _row(rows, method="frozen_rollout")
    assert float(frozen["f2_mean"]) == pytest.approx(0.06)
    assert float(frozen["f2_sd"]) == pytest.approx(math.sqrt(0.0008 / 3), rel=1e-5)  # over its 4 repetitions
    assert frozen["sd_over"] == "repetitions" and frozen["n_runs"] == "1"
    assert float(frozen["paper_precision"]) == 0.65
    sup = _row(rows, method="sup_lora_qkv_mlp")
    assert float(sup["f2_mean"]) == pytest.approx(0.04)  # run means 0.05, 0.04, 0.03
    assert float(sup["recall_mean"]) == pytest.approx(0.012 * 5 / 8)  # 3 of 8 folds per run have zero recall
    assert float(_row(rows, method="stratified_random")["f2_mean"]) == pytest.approx(PREVALENCE, rel=1e-5)
    always = _row(rows, method="always_hazard")
    assert float(always["f2_mean"]) == pytest.approx(5 / 28, rel=1e-5)  # 5π/(4π+1) at π = 1/24
    assert float(always["recall_mean"]) == 1.0
    markdown = (out / "table1.md").read_text()
    assert "| GAFT QKV+MLP | 2.06M | 0.3500 ± 0.0500 |" in markdown
    assert "| VPT | 0.05M |" in markdown and "| Frozen DINOv2 | none | 0.0600 ± 0.0163 |" in markdown
    # the best single run, as the paper quotes one (GAFT QKV+MLP best run F2 = 0.570)
    assert (float(gaft["best_run_f2"]), gaft["best_run"], float(gaft["paper_best_run_f2"])) == (
        pytest.approx(0.40), "2", 0.570)
    assert frozen["best_run_f2"] == "" and _row(rows, method="gaft_qkv")["paper_best_run_f2"] == ""
    assert "| 0.4000 (run 2) |" in markdown and markdown.rstrip().endswith("| 0.570 |")


def test_table2_cells(report):
    out, _ = report
    sup = _row(_csv(out / "table2.csv"), method="sup_lora_qkv_mlp")
    assert float(sup["inner_cv_f2"]) == pytest.approx(0.95) and float(sup["outer_train_f2"]) == pytest.approx(0.99)
    assert float(sup["zero_recall_pct"]) == pytest.approx(37.5)
    # folds with a hit predict tp 1 + fp 7 of 1440 frames, zero-recall folds 3 of 1440
    assert float(sup["predicted_positive_pct"]) == pytest.approx(100 * (5 * 8 + 3 * 3) / 8 / 1440, rel=1e-5)
    assert (float(sup["paper_inner_cv_f2"]), float(sup["paper_outer_train_f2"])) == (0.952, 0.987)
    always = _row(_csv(out / "table2.csv"), method="always_hazard")
    assert float(always["predicted_positive_pct"]) == 100.0 and float(always["zero_recall_pct"]) == 0.0


def test_table3_cells(report):
    out, _ = report
    rows = _csv(out / "table3.csv")
    pooling = [r["setting"] for r in rows if r["group"] == "pooling"]
    assert pooling == ["cls", "mean", "rollout"]
    cls = _row(rows, group="pooling", setting="cls")
    assert float(cls["f2_mean"]) == pytest.approx(0.01) and float(cls["paper_f2"]) == 0.0095
    weak = _row(rows, group="beta_kl", setting="0.001")
    assert float(weak["f2_mean"]) == pytest.approx(0.11)  # run means 0.06, 0.16
    assert float(weak["f2_sd"]) == pytest.approx(0.1 / math.sqrt(2))
    assert (weak["sd_over"], float(weak["paper_f2"]), float(weak["paper_f2_sd"])) == ("runs", 0.0596, 0.0624)
    assert float(_row(rows, group="beta_kl", setting="0.05")["paper_f2"]) == 0.2587
    assert {r["method"] for r in rows if r["kind"] == "reference"} == {"stratified_random", "always_hazard"}
    assert (
        "| β_kl, QKV/RANSAC | 0.001 | GAFT QKV | 0.1100 ± 0.0707 | runs | 2 × 4 | — | 0.0596 ± 0.0624 |"
        in (out / "table3.md").read_text()
    )


def test_table3_has_the_lora_alpha_rows_with_their_scales(report):
    out, _ = report
    rows = _csv(out / "table3.csv")
    alpha = [r for r in rows if r["group"] == "alpha"]
    assert [r["setting"] for r in alpha] == ["absolute", "ratio"]
    absolute, ratio = alpha
    assert float(ratio["f2_mean"]) == pytest.approx(0.17)  # run means 0.12, 0.22
    assert float(absolute["lora_scale"]) == 0.5 and float(ratio["lora_scale"]) == pytest.approx(0.5 / 32)
    assert ratio["paper_f2"] == "" and ratio["factor"] == "LoRA α reading, QKV/RANSAC, r=32"
    # the groups in the paper's order, gaft's own alpha row after rank and before the prior variants
    groups = [r["group"] for r in rows if r["kind"] == "entry"]
    assert groups == ["pooling"] * 3 + ["beta_kl"] * 2 + ["alpha"] * 2
    markdown = (out / "table3.md").read_text()
    assert "| LoRA α reading, QKV/RANSAC, r=32 | ratio | GAFT QKV | 0.1700 ± 0.0707 | runs | 2 × 4 | 0.0156 | — |" \
        in markdown
    assert "α/r = 0.0156 (`alpha_mode: ratio`" in markdown and "D7.1" in markdown


def test_paired_delta_f2(report):
    out, result = report
    rows = {r["b"]: r for r in _csv(out / "paired.csv")}
    frozen = rows["frozen_rollout"]
    assert float(frozen["delta_f2"]) == pytest.approx(0.29)  # frozen pairs with each of the three runs
    assert (frozen["n_runs"], frozen["n_pairs"]) == ("3", "24")
    assert float(frozen["low"]) < 0.29 < float(frozen["high"])
    assert float(frozen["paper_delta_f2"]) == 0.315
    # within-run differences vs GAFT QKV are constant, so only the three run means (0.05, 0.08, 0.11) vary
    qkv = rows["gaft_qkv"]
    assert float(qkv["delta_f2"]) == pytest.approx(0.08)
    assert (float(qkv["low"]), float(qkv["high"])) == (pytest.approx(0.05), pytest.approx(0.11))
    assert rows["vpt_deep"]["status"].startswith("not paired")  # two VPT runs against three GAFT runs
    assert any("vpt_deep not computed" in n for n in result["notes"])


def test_report_markdown_figure_and_json(report):
    out, result = report
    text = (out / "report.md").read_text()
    for needle in ("2000 draws", "seed 0", "![Figure 2", "figure2.png", LEAKAGE_NOTE, "## Table 3", "3 × 4"):
        assert needle in text, needle
    png = (out / "figure2.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000
    import matplotlib.image

    image = matplotlib.image.imread(out / "figure2.png")
    assert image.shape[0] >= 600 and image.shape[1] >= 1500
    assert image[..., :3].std() > 0.05  # something was drawn
    assert json.loads((out / "report.json").read_text())["draws"] == 2000
    assert set(result["files"]) >= {"table1.csv", "table2.md", "table3.csv", "figure2.png", "report.md"}
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]  # atomic writes leave no temp files


def test_cli_report_and_missing_reference(tmp_path, capsys):
    write_run(tmp_path / "runs", "frozen_rollout", None, base=0.06)
    write_run(tmp_path / "runs", "sup_lora_qkv", 0, base=0.01, adapter_params=589_824)
    assert main(["report", str(tmp_path / "runs"), "--out", str(tmp_path / "out"), "--draws", "100"]) == 0
    captured = capsys.readouterr()
    assert "reference method 'gaft_qkv_mlp' is not among the runs" in captured.err
    assert (tmp_path / "out" / "figure2.png").stat().st_size > 10_000
    assert main(["report", str(tmp_path / "runs"), "--out", str(tmp_path / "out2"), "--reference", "frozen_rollout",
                 "--draws", "100"]) == 0  # fmt: skip
    paired = _csv(tmp_path / "out2" / "paired.csv")
    assert [r["b"] for r in paired] == ["sup_lora_qkv"] and float(paired[0]["delta_f2"]) == pytest.approx(0.05)
    assert main(["report", str(tmp_path / "nowhere"), "--out", str(tmp_path / "out3")]) == 2
    assert "not a directory" in capsys.readouterr().err


# a study of another backbone: honest labels and the Stage 1 evidence ------------------------------------------


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = build_demo_study(tmp_path_factory.mktemp("demo") / "study")
    loso = [out / "frozen_rollout" / "loso", *(out / "gaft_qkv_mlp" / f"run{k}" / "loso" for k in range(2))]
    return out, build_report(loso, out / "report", draws=200, seed=0)  # as gaft study passes them


def test_a_tiny_random_backbone_is_not_called_dinov2(demo):
    out, result = demo
    report = out / "report"
    names = {r["method"]: r["name"] for r in _csv(report / "table1.csv")}
    assert names["frozen_rollout"] == "Frozen tiny ViT, random init"  # known random: same values as the adapters'
    assert names["gaft_qkv_mlp"] == "GAFT QKV+MLP"
    assert result["backbones"]["frozen_rollout"] == {"name": "tiny", "random_init": True,
                                                     "text": "tiny ViT, random init"}
    for table in ("table1.md", "table2.md", "paired.md", "events.md", "table3.md"):
        assert "DINOv2" not in (report / table).read_text(), table
    assert _csv(report / "paired.csv")[0]["name_b"] == "Frozen tiny ViT, random init"
    first = (report / "report.md").read_text().split("\n## ")[0]
    assert "not comparable" in first and "tiny ViT, random init" in first


def test_the_report_shows_the_stage1_evidence_of_each_run(demo):
    out, result = demo
    report = out / "report"
    rows = _csv(report / "stage1.csv")
    assert [(r["entry"], r["run"]) for r in rows] == [("gaft_qkv_mlp", "0"), ("gaft_qkv_mlp", "1")]
    for row in rows:
        geo_f, geo_a, r_f, r_a, kl = EVIDENCE[int(row["run"])]
        got = [float(row[k]) for k in ("loss_geo_frozen", "loss_geo_adapted", "corr_frozen", "corr_adapted", "loss_kl")]
        assert got == pytest.approx([geo_f, geo_a, r_f, r_a, kl])
        assert (report / row["figure"]).is_file() and row["backbone"] == "tiny, random init"
    # run 0 is found beside its adapter's checkpoints, run 1 (adapter moved) in the study layout
    assert rows[0]["path"].endswith("run0/stage1/stage1_evidence.json")
    assert rows[1]["path"].endswith("run1/stage1/stage1_evidence.json")
    text = (report / "report.md").read_text()
    assert "## Stage 1 evidence" in text and "| gaft_qkv_mlp | 0 | 11 / 12 | 0.2000 | 0.0500 | 0.100 | 0.800 |" in text
    assert "![Stage 1 evidence: gaft_qkv_mlp, run 0](stage1/gaft_qkv_mlp_run0.png)" in text
    assert "stage1/gaft_qkv_mlp_run1.png" in (report / "stage1.md").read_text()  # linked, not embedded
    assert "stage1/gaft_qkv_mlp_run1.png" not in text.split("## Stage 1 evidence")[1].split("\n\n", 3)[-1]
    assert result["stage1"][0]["corr_adapted"] == 0.8


def test_gaft_report_accepts_stage1_folders_and_notes_missing_evidence(demo, tmp_path):
    from report_fixtures import lora_adapter_file, write_evidence

    out, _ = demo
    other = tmp_path / "lone" / "stage1"  # a Stage 1 run no evaluation uses
    write_evidence(other, 1, {"name": "tiny", "weights": None, "weights_sha256": "0" * 64})
    adapter = lora_adapter_file(tmp_path / "old" / "checkpoints" / "best.adapter.safetensors")  # no evidence
    write_run(tmp_path / "runs", "gaft_qkv", 0, base=0.2, adapter_file=adapter)
    result = build_report([out / "frozen_rollout", out / "gaft_qkv_mlp", tmp_path / "runs", other],
                          tmp_path / "report", draws=100, seed=0)
    entries = [(r["entry"], r["run"]) for r in result["stage1"]]
    assert entries == [("gaft_qkv_mlp", 0), ("gaft_qkv_mlp", 1), ("/".join(other.parts[-3:]), 1)]
    assert any("gaft_qkv: no Stage 1 evidence" in n for n in result["notes"])


def test_report_is_reproducible(tmp_path):
    build_study(tmp_path / "runs")
    first = build_report(tmp_path / "runs", tmp_path / "a", draws=300, seed=5)
    second = build_report(tmp_path / "runs", tmp_path / "b", draws=300, seed=5)
    assert [r.get("low") for r in first["paired"]] == [r.get("low") for r in second["paired"]]
    assert (tmp_path / "a" / "paired.csv").read_text() == (tmp_path / "b" / "paired.csv").read_text()
    assert np.isfinite([r["f2_mean"] for r in first["table1"]]).all()


def test_the_lora_scale_note_says_whether_the_rank_rows_held_the_scale():
    from gaft.evaluation.report.tables import table3_markdown

    def rows(scales):
        return [{"kind": "entry", "group": "rank", "factor": "Rank", "setting": str(r), "method": "gaft_qkv",
                 "f2_mean": 0.1, "f2_sd": 0.01, "sd_over": "runs", "n_runs": 5, "n_repetitions": 50, "lora_scale": s}
                for r, s in scales.items()]  # fmt: skip

    held = table3_markdown(rows({8: 0.5, 16: 0.5, 32: 0.5}))
    assert "The rank rows keep one scale (0.5) at every r" in held and "| 0.5 |" in held
    moved = table3_markdown(rows({8: 0.5 / 8, 32: 0.5 / 32}))
    assert "The rank rows' scale changes with r" in moved and "| 0.0625 |" in moved
