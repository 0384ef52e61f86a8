"""Run and method statistics, pairing on (run, repetition, direction), hierarchical bootstrap."""

from __future__ import annotations

import json
import math
import time

import numpy as np
import pytest
from report_fixtures import evaluations, split_id, write_run

from gaft.evaluation.evaluations import NO_RUN
from gaft.evaluation.runs import RunDirectoryError, load_runs
from gaft.evaluation.schema import ResultsFileError, read_results
from gaft.evaluation.stats import (
    PairingError,
    bootstrap_distribution,
    hierarchical_bootstrap,
    pad_groups,
    paired_differences,
    repetition_mean_sd,
    run_and_method_stats,
)


def _rows(label, run, f2_by_rep, seed=0):
    """Rows of one run: f2_by_rep[rep] = (direction 0, direction 1)."""
    return [
        (label, run, rep, str(d), split_id(seed, rep, str(d)), value)
        for rep, pair in enumerate(f2_by_rep)
        for d, value in enumerate(pair)
    ]


def test_within_and_between_run_sd_on_a_hand_example():
    # run 0: repetition scores 0.1, 0.3 (mean 0.2, SD sqrt(0.02)); run 1: 0.5, 0.9 (mean 0.7, SD sqrt(0.08))
    ev = evaluations(_rows("m", 0, [(0.1, 0.1), (0.2, 0.4)]) + _rows("m", 1, [(0.6, 0.4), (1.0, 0.8)]))
    runs, methods = run_and_method_stats(ev, "f2")
    order = np.argsort(runs.run)
    np.testing.assert_allclose(runs.mean[order], [0.2, 0.7])
    np.testing.assert_allclose(runs.sd[order], [math.sqrt(0.02), math.sqrt(0.08)])
    np.testing.assert_array_equal(runs.n_repetitions, [2, 2])
    row = methods.row("m")
    assert row["mean"] == pytest.approx(0.45)
    assert row["sd_between"] == pytest.approx(math.sqrt(2 * 0.25**2))  # SD of (0.2, 0.7), ddof 1
    assert row["sd_within"] == pytest.approx((math.sqrt(0.02) + math.sqrt(0.08)) / 2)
    assert row["sd"] == row["sd_between"] and row["sd_over"] == "runs"
    assert row["n_runs"] == 2 and row["n_repetitions"] == 2


def test_repetition_mean_sd_is_the_run_statistic_of_one_run():
    f2 = [(0.1, 0.1), (0.2, 0.4), (0.35, 0.25)]  # repetition scores 0.1, 0.3, 0.3
    runs, _ = run_and_method_stats(evaluations(_rows("m", 0, f2)), "f2")
    values = np.array([v for pair in f2 for v in pair])
    mean, sd = repetition_mean_sd(values, np.repeat([0, 1, 2], 2))
    assert (mean, sd) == (runs.mean[0], runs.sd[0])  # the same bits, not only close
    assert mean == pytest.approx(0.7 / 3) and sd == pytest.approx(np.std([0.1, 0.3, 0.3], ddof=1))
    assert math.isnan(repetition_mean_sd(np.array([0.2, 0.4]), np.array([0, 0]))[1])  # one repetition: no SD


def test_method_without_runs_reports_sd_over_repetitions():
    ev = evaluations(_rows("frozen_rollout", None, [(0.04, 0.06), (0.08, 0.08), (0.02, 0.02)]))
    row = run_and_method_stats(ev, "f2")[1].row("frozen_rollout")
    assert row["mean"] == pytest.approx(0.05)
    assert math.isnan(row["sd_between"])
    assert row["sd"] == pytest.approx(np.std([0.05, 0.08, 0.02], ddof=1))
    assert row["sd_over"] == "repetitions" and row["n_runs"] == 1


def test_pairing_ignores_row_order():
    rng = np.random.default_rng(3)
    rows = []
    for run in range(3):
        rows += _rows("a", run, rng.uniform(0.2, 0.5, (4, 2)))
        rows += _rows("b", run, rng.uniform(0.0, 0.2, (4, 2)))
    ev = evaluations(rows)
    shuffled = evaluations([rows[i] for i in rng.permutation(len(rows))])
    first, second = paired_differences(ev, "a", "b"), paired_differences(shuffled, "a", "b")
    assert first.estimate == pytest.approx(second.estimate)

    def by_key(p):
        return sorted(zip(p.run.tolist(), p.repetition.tolist(), p.direction.tolist(), p.delta.tolist()))

    keys_first, keys_second = by_key(first), by_key(second)
    assert [k[:3] for k in keys_first] == [k[:3] for k in keys_second]
    np.testing.assert_allclose([k[3] for k in keys_first], [k[3] for k in keys_second])
    # a pair is the same (run, repetition, direction) on both sides, not the same row number
    table = {(r[0], r[1], r[2], r[3]): r[5] for r in rows}
    for run, rep, d, delta in by_key(first):
        assert delta == pytest.approx(table[("a", run, rep, d)] - table[("b", run, rep, d)])


def test_method_without_runs_pairs_with_every_run():
    frozen = [(0.05, 0.07), (0.06, 0.06)]
    rows = _rows("frozen_rollout", None, frozen)
    for run in range(4):
        rows += _rows("gaft", run, [(0.3 + 0.1 * run, 0.3 + 0.1 * run)] * 2)
    ev = evaluations(rows)
    pairs = paired_differences(ev, "gaft", "frozen_rollout")
    assert pairs.delta.size == 4 * 2 * 2
    runs, means = pairs.run_means()
    np.testing.assert_array_equal(runs, [0, 1, 2, 3])
    np.testing.assert_allclose(means, 0.3 + 0.1 * np.arange(4) - 0.06)
    reverse = paired_differences(ev, "frozen_rollout", "gaft")
    assert reverse.estimate == pytest.approx(-pairs.estimate)
    assert NO_RUN not in pairs.run


def test_different_split_ids_are_refused_with_their_names():
    rows = _rows("a", 0, [(0.3, 0.3)] * 3) + _rows("b", 0, [(0.1, 0.1)] * 3)
    label, run, rep, direction, _, f2 = rows[-1]  # b, run 0, repetition 2, direction 1
    rows[-1] = (label, run, rep, direction, "deadbeef", f2)
    with pytest.raises(PairingError) as err:
        paired_differences(evaluations(rows), "a", "b")
    message = str(err.value)
    assert "'a'" in message and "'b'" in message
    assert "run 0, repetition 2, direction '1'" in message
    assert "deadbeef" in message and split_id(0, 2, "1") in message


def test_missing_partners_are_refused():
    rows = _rows("a", 0, [(0.3, 0.3)] * 3) + _rows("a", 1, [(0.3, 0.3)] * 3) + _rows("b", 0, [(0.1, 0.1)] * 3)
    with pytest.raises(PairingError, match=r"6 evaluation\(s\) of 'a' have no partner in 'b', e\.g\. run 1"):
        paired_differences(evaluations(rows), "a", "b")
    missing_rep = _rows("a", 0, [(0.3, 0.3)] * 3) + _rows("b", 0, [(0.1, 0.1)] * 2)
    with pytest.raises(PairingError, match="repetition 2"):
        paired_differences(evaluations(missing_rep), "a", "b")


def test_bootstrap_coverage_on_simulated_hierarchical_data():
    # 200 simulated studies: 10 runs with run effects (SD 0.05), 25 paired evaluations each (noise SD 0.2)
    sims, runs, evals, true_delta = 200, 10, 25, 0.1
    rng = np.random.default_rng(2024)
    data = true_delta + rng.normal(0, 0.05, (sims, runs, 1)) + rng.normal(0, 0.2, (sims, runs, evals))
    counts = np.full((sims, runs), evals)
    dist = bootstrap_distribution(data, counts, draws=1000, rng=np.random.default_rng(7))  # [sims, draws]
    low, high = np.quantile(dist, [0.025, 0.975], axis=1)
    coverage = np.mean((low <= true_delta) & (true_delta <= high))
    assert 0.90 <= coverage <= 0.99, coverage
    # the distribution is centred on each study's estimate (mean of run means)
    np.testing.assert_allclose(dist.mean(axis=1), data.mean(axis=(1, 2)), atol=0.01)


def test_bootstrap_is_seeded_and_uses_mean_of_run_means():
    values = np.array([2.0, 0.0, 0.0, 1.0])
    groups = np.array([5, 9, 9, 9])  # run 5 has one evaluation, run 9 three
    result = hierarchical_bootstrap(values, groups, draws=500, seed=1)
    assert result.estimate == pytest.approx((2.0 + 1.0 / 3.0) / 2)  # not the pooled mean 0.75
    assert (result.n_runs, result.n_values, result.draws) == (2, 4, 500)
    noisy = np.random.default_rng(0).normal(size=40)
    runs = np.repeat(np.arange(4), 10)
    first = hierarchical_bootstrap(noisy, runs, draws=500, seed=1)
    again = hierarchical_bootstrap(noisy, runs, draws=500, seed=1)
    other = hierarchical_bootstrap(noisy, runs, draws=500, seed=2)
    assert (again.low, again.high) == (first.low, first.high)
    assert (other.low, other.high) != (first.low, first.high)


def test_bootstrap_never_draws_the_padding():
    values = np.concatenate([np.full(1, 5.0), np.full(7, 6.0), np.full(3, 7.0)])
    groups = np.repeat([0, 1, 2], [1, 7, 3])
    padded, counts = pad_groups(values, groups)
    assert padded.shape == (3, 7) and counts.tolist() == [1, 7, 3]
    dist = bootstrap_distribution(padded[None], counts[None], draws=2000, rng=np.random.default_rng(0))
    assert dist.min() >= 5.0 and dist.max() <= 7.0  # padding zeros would pull a draw below 5
    constant = hierarchical_bootstrap(np.full(6, 0.25), np.repeat([0, 1], 3), draws=100)
    assert constant.low == pytest.approx(0.25) and constant.high == pytest.approx(0.25)


def test_bootstrap_of_ten_thousand_draws_is_fast():
    rng = np.random.default_rng(0)
    values = rng.normal(0.3, 0.1, 1000)  # 10 runs × 100 paired evaluations, the paper's size
    start = time.perf_counter()
    result = hierarchical_bootstrap(values, np.repeat(np.arange(10), 100), draws=10_000, seed=0)
    assert time.perf_counter() - start < 10.0
    assert result.low < 0.3 < result.high


def test_load_runs_reads_the_run_directory_contract(tmp_path):
    write_run(tmp_path, "gaft_qkv_mlp", 0, base=0.3)
    write_run(tmp_path, "frozen_rollout", None, base=0.06)
    ev = load_runs([tmp_path])
    assert sorted(ev.labels()) == ["frozen_rollout", "gaft_qkv_mlp"]
    assert len(ev) == 16
    assert set(ev.run[ev.label == "frozen_rollout"]) == {NO_RUN}


def test_read_results_types_every_column(tmp_path):
    run = write_run(tmp_path, "gaft_qkv", 0, base=0.3)
    rows = read_results(run / "results.csv")
    assert len(rows) == 8
    first = rows[0]
    assert (first["repetition"], first["direction"], first["tp"], first["zero_recall"]) == (0, 0, 30, 0)
    assert all(type(first[c]) is int for c in ("repetition", "direction", "tp", "fp", "fn", "tn", "zero_recall"))
    assert first["heldout_scenario"] == "log" and first["split_id"] == split_id(0, 0, "0")
    assert first["f2"] == pytest.approx(0.3 - 0.03 + 0.02) and type(first["threshold"]) is float
    lines = (run / "results.csv").read_text().splitlines()
    lines[2] = lines[2].replace(",30,", ",many,", 1)  # tp of the second evaluation
    (run / "results.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(ResultsFileError, match=r"results\.csv, line 3, column 'tp': expected an integer, got 'many'"):
        read_results(run / "results.csv")


def test_loader_errors_name_the_file_and_what_was_expected(tmp_path):
    run = write_run(tmp_path / "a", "gaft_qkv", 0, base=0.3)
    text = (run / "results.csv").read_text().splitlines()
    (run / "results.csv").write_text("\n".join([text[0].replace("split_id,", ""), *text[1:]]) + "\n")
    with pytest.raises(RunDirectoryError, match=r"results\.csv, line 1: missing column\(s\) split_id"):
        load_runs([run])

    run = write_run(tmp_path / "b", "gaft_qkv", 0, base=0.3)
    lines = (run / "results.csv").read_text().splitlines()
    lines[3] = lines[3].replace("0.5,", "half,", 1)  # threshold of the third evaluation
    (run / "results.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(RunDirectoryError, match=r"line 4, column 'threshold': expected a number, got 'half'"):
        load_runs([run])

    run = write_run(tmp_path / "c", "gaft_qkv", 0, base=0.3)
    summary = json.loads((run / "summary.json").read_text())
    del summary["references"]
    (run / "summary.json").write_text(json.dumps(summary))
    with pytest.raises(RunDirectoryError, match=r"summary\.json: missing key\(s\) references"):
        load_runs([run])

    first = write_run(tmp_path / "d", "gaft_qkv", 1, base=0.3)
    second = write_run(tmp_path / "e", "gaft_qkv", 1, base=0.3)
    with pytest.raises(RunDirectoryError, match="are both 'gaft_qkv', run 1") as err:
        load_runs([first, second])
    assert str(first) in str(err.value) and str(second) in str(err.value)

    (tmp_path / "empty").mkdir()
    with pytest.raises(RunDirectoryError, match="no run directory"):
        load_runs([tmp_path / "empty"])
    with pytest.raises(RunDirectoryError, match="not a directory"):
        load_runs([tmp_path / "missing"])
