"""Supervised PEFT baselines (docs/method.md §10).

The module, per-split protocol evaluation, ``gaft supervised`` end to end.
"""

import csv
import json
import logging
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from gaft.adapters import LoRAQKV
from gaft.backbone import BackboneConfig
from gaft.cli import main
from gaft.evaluation.features import FeatureTable, synthetic_feature_table
from gaft.evaluation.protocol import RESULT_COLUMNS, ProtocolConfig, ProtocolError, read_results, run_protocol
from gaft.evaluation.splits import LosoSplitter
from gaft.modules.supervised import SupervisedAdaptation
from gaft.pipelines.supervised import LEAKAGE_CAVEAT, SupervisedBaseline, instantiate, pair_seed
from gaft.reproducibility import RESULTS_RTOL, relative_difference

REPO = Path(__file__).resolve().parents[2]
BASELINES = REPO / "configs" / "baselines"
SIZE = 42
pytestmark = [pytest.mark.filterwarnings("ignore::gaft.backbone.RandomInitWarning"),
              pytest.mark.filterwarnings("ignore::UserWarning"),
              pytest.mark.filterwarnings("ignore::lightning.fabric.utilities.warnings.PossibleUserWarning"),
              pytest.mark.usefixtures("one_thread", "plain_argv")]


def make_shortcut_set(root: Path, positives: int = 6, normals: int = 24, shift: int = 70, seed: int = 0) -> Path:
    """A hazard set with a planted scenario-specific shortcut: ``log`` frames are brighter than the normals,
    ``protrusion`` frames darker, and nothing else tells a hazard apart.

    A model that learns "brighter than usual" from the logs scores the darker protrusions below the normals
    (and the other way round), so it fits its source scenario and fails on the held-out one: Table 2's pattern.
    """
    rng = np.random.default_rng(seed)
    (root / "img").mkdir(parents=True, exist_ok=True)
    lines = ["path,label,scenario,sequence"]
    frames = [("log", +shift)] * positives + [("protrusion", -shift)] * positives + [("", 0)] * normals
    for i, (scenario, offset) in enumerate(frames):
        img = np.clip(rng.integers(70, 150, size=(48, 64, 3)) + offset, 0, 255).astype(np.uint8)
        cv2.imwrite(str(root / f"img/{i:03d}.png"), img)
        label = int(bool(scenario))
        sequence = f"{scenario}-run{i % positives // 2}" if label else f"traverse{i // 8}"
        lines.append(f"img/{i:03d}.png,{label},{scenario},{sequence}")
    (root / "manifest.csv").write_text("\n".join(lines) + "\n")
    return root


@pytest.fixture(scope="module")
def shortcut_root(tmp_path_factory):
    return make_shortcut_set(tmp_path_factory.mktemp("shortcut"))


def _args(config: str, root: Path, out: Path, *extra: str) -> list[str]:
    return [
        "--config", str(BASELINES / config),
        "--data.root", str(root), "--data.size", str(SIZE), "--data.num_workers", "0", "--data.variants", "3",
        "--data.batch_size", "16",
        "--backbone.name", "tiny", "--backbone.img_size", str(SIZE),
        "--trainer.max_epochs", "1", "--trainer.accelerator", "cpu", "--trainer.enable_progress_bar", "false",
        "--protocol.repetitions", "2", "--protocol.folds", "3", "--protocol.chunk", "2",
        "--protocol.probe.steps", "100", "--protocol.tensorboard", "false", "--protocol.progress", "false",
        "--out_dir", str(out), "--cache_dir", "null", "--tensorboard", "false",
        *extra,
    ]


# the module -------------------------------------------------------------------------------------


def test_only_adapter_and_head_train_and_the_head_starts_at_zero():
    module = SupervisedAdaptation(BackboneConfig(name="tiny", img_size=SIZE), LoRAQKV(r=2))
    trainable = {n for n, p in module.named_parameters() if p.requires_grad}
    assert trainable == {*(f"backbone.{n}" for n, _ in module.adapter.named_parameters()),
                         "head.linear.weight", "head.linear.bias"}
    logits = module(torch.randn(3, 3, SIZE, SIZE))
    assert logits.shape == (3,) and torch.equal(logits, torch.zeros(3))  # zero-init head


def test_training_steps_lower_the_focal_loss_and_move_the_adapter():
    torch.manual_seed(0)
    module = SupervisedAdaptation(BackboneConfig(name="tiny", img_size=SIZE), LoRAQKV(r=2), lr=1e-2)
    images, labels = torch.randn(8, 3, SIZE, SIZE), torch.tensor([1.0, 0, 0, 1, 0, 0, 1, 0])
    images[labels == 1] += 1.0
    optimizer = torch.optim.AdamW([*module.adapter.parameters(), *module.head.parameters()], lr=1e-2)
    from gaft.heads.focal import focal_loss

    losses = []
    for _ in range(15):
        loss = focal_loss(module(images), labels, alpha=0.75, gamma=2.0)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(float(loss))
    assert losses[-1] < 0.5 * losses[0]
    lora_b = [p for n, p in module.adapter.named_parameters() if n.endswith("lora_B")]
    assert lora_b and all(p.abs().sum() > 0 for p in lora_b)  # B starts at zero: it moved


def test_invalid_training_settings_name_the_key():
    with pytest.raises(ValueError, match="training.lr must be > 0"):
        SupervisedAdaptation(BackboneConfig(name="tiny", img_size=SIZE), LoRAQKV(r=2), lr=0.0)
    with pytest.raises(ValueError, match="training.pooling"):
        SupervisedAdaptation(BackboneConfig(name="tiny", img_size=SIZE), LoRAQKV(r=2), pooling="max")


def test_pair_seeds_differ_by_repetition_and_direction_and_repeat():
    seeds = {pair_seed(0, r, d) for r in range(5) for d in range(2)}
    assert len(seeds) == 10 and pair_seed(3, 1, 0) == pair_seed(3, 1, 0) != pair_seed(4, 1, 0)


# the protocol on per-split features -------------------------------------------------------------


def _frames(table: FeatureTable) -> FeatureTable:
    return FeatureTable(np.zeros((len(table), 0)), table.label, table.scenario, table.source, table.is_augmented,
                        table.frame_id, meta={"method": "per_split"})


@pytest.mark.numerics
def test_per_split_features_give_the_confusions_of_the_shared_table(tmp_path):
    table = synthetic_feature_table({"a": 8, "b": 7}, normals=60, variants=3, dim=8, signal="shared", seed=1)
    cfg = ProtocolConfig(repetitions=3, folds=3, chunk=3, progress=False, tensorboard=False)
    shared = run_protocol(table, tmp_path / "shared", cfg)
    calls = []

    def features_for(repetition, direction):
        calls.append((repetition, direction))
        return table

    per = run_protocol(_frames(table), tmp_path / "per", replace(cfg, tensorboard=True), features_for=features_for,
                       method_settings={"x": 1})
    assert calls == [(r, d) for r in range(3) for d in range(2)]
    assert list((tmp_path / "per" / "tensorboard").glob("events.out.tfevents.*"))
    # One split at a time against three repetitions batched: the probes' float sums run in another order, so
    # the contract promises agreement within its tolerance, not bits (gaft.reproducibility). The counts are
    # exact: this table's signal puts every held-out score far from the threshold.
    a, b = read_results(tmp_path / "shared" / "results.csv"), read_results(tmp_path / "per" / "results.csv")
    for column in ("repetition", "direction", "split_id", "tp", "fp", "fn", "tn"):
        assert [r[column] for r in a] == [r[column] for r in b], column
    for x, y in zip(a, b):
        assert relative_difference(float(x["threshold"]), float(y["threshold"])) <= RESULTS_RTOL
    assert per["metrics"]["f2"]["mean"] == pytest.approx(shared["metrics"]["f2"]["mean"], abs=1e-6)
    assert set(per) == set(shared) and per["method"] == "per_split"


def test_per_split_resume_evaluates_only_missing_pairs_and_refuses_other_settings(tmp_path):
    table = synthetic_feature_table({"a": 6, "b": 6}, normals=40, variants=2, dim=6, signal="shared", seed=2)
    cfg = ProtocolConfig(repetitions=2, folds=3, progress=False, tensorboard=False)
    kw = dict(method_settings={"lr": 1e-3})
    run_protocol(_frames(table), tmp_path, cfg, features_for=lambda r, d: table, **kw)
    results = tmp_path / "results.csv"
    lines = results.read_text().splitlines()
    results.write_text("\n".join([lines[0], *lines[1:3], lines[4]]) + "\n")  # drop (1, 0)
    calls = []
    run_protocol(_frames(table), tmp_path, cfg, features_for=lambda r, d: calls.append((r, d)) or table, **kw)
    assert calls == [(1, 0)]
    assert [(r["repetition"], r["direction"]) for r in read_results(results)] == [(0, 0), (0, 1), (1, 0), (1, 1)]
    with pytest.raises(ProtocolError, match="method_settings"):
        run_protocol(_frames(table), tmp_path, cfg, features_for=lambda r, d: table, method_settings={"lr": 1e-2})


def test_per_split_features_must_list_the_same_rows(tmp_path):
    table = synthetic_feature_table({"a": 5, "b": 5}, normals=30, variants=2, dim=4, seed=3)
    other = synthetic_feature_table({"a": 5, "b": 5}, normals=31, variants=2, dim=4, seed=3)
    with pytest.raises(ProtocolError, match=r"features_for\(0, 0\) returned .* other rows"):
        config = ProtocolConfig(repetitions=1, folds=3, progress=False, tensorboard=False)
        run_protocol(_frames(table), tmp_path, config, features_for=lambda r, d: other)


# gaft supervised end to end ---------------------------------------------------------------------


@pytest.mark.parametrize("config", ["sup_lora_qkv.yaml", "sup_lora_qkv_mlp.yaml", "vpt_deep.yaml", "adaptformer.yaml"])
def test_every_baseline_runs_end_to_end_in_the_schema_of_gaft(config, shortcut_root, tmp_path):
    out = tmp_path / "run"
    assert main(["supervised", *_args(config, shortcut_root, out, "--seed", "2")]) == 0
    with (out / "results.csv").open() as handle:
        reader = csv.DictReader(handle)
        assert tuple(reader.fieldnames) == RESULT_COLUMNS
        rows = list(reader)
    assert [(int(r["repetition"]), int(r["direction"])) for r in rows] == [(0, 0), (0, 1), (1, 0), (1, 1)]
    summary = json.loads((out / "summary.json").read_text())
    baseline = instantiate(_args(config, shortcut_root, out))
    assert summary["method"] == config.removesuffix(".yaml") and summary["run"] == 2
    shapes = BackboneConfig(name="tiny", img_size=SIZE).build()
    from gaft.adapters import ADAPTERS

    assert summary["adapter_params"] == ADAPTERS.build(baseline.adapter_spec).inject(shapes).num_parameters() > 0
    for key in ("f2", "recall", "precision", "inner_cv_f2", "outer_train_f2", "predicted_positive_rate"):
        assert summary["metrics"][key]["mean"] is not None, key
    assert summary["zero_recall_rate"] is not None and summary["repetitions_done"] == 2
    assert summary["protocol"]["folds"] == 3 and summary["counts"]["variants"] == 12 * 3
    # each pair's adapter was trained on that pair's split (the protocol's), from its own seed
    splits = {(int(r["repetition"]), int(r["direction"])): r["split_id"] for r in rows}
    for (rep, direction), split_id in splits.items():
        record = json.loads((out / "models" / f"rep{rep:03d}_dir{direction}" / "adapter.json").read_text())
        assert record["training"]["split_id"] == split_id
        assert record["training"]["pair_seed"] == pair_seed(2, rep, direction)
        assert record["training"]["global_step"] > 0


def test_planted_shortcut_reproduces_table2_pattern(shortcut_root, tmp_path):
    out = tmp_path / "shortcut"
    baseline = instantiate(_args("sup_lora_qkv_mlp.yaml", shortcut_root, out, "--trainer.max_epochs", "2",
                                 "--adapter.init_args.r", "4", "--data.variants", "4"))
    summary = baseline.run()
    m = summary["metrics"]
    # fits the source scenario ...
    assert m["inner_cv_f2"]["mean"] > 0.8 and m["outer_train_f2"]["mean"] > 0.8
    # ... and fails on the held-out one: below even the always-hazard reference
    assert m["f2"]["mean"] < 0.1 < summary["references"]["always_hazard_f2"]
    assert summary["zero_recall_rate"] >= 0.75 and m["predicted_positive_rate"]["mean"] < 0.1


def test_single_training_per_direction_notes_the_leak_and_resumes(shortcut_root, tmp_path, caplog):
    out = tmp_path / "once"
    args = _args("sup_lora_qkv.yaml", shortcut_root, out, "--retrain_every_repetition", "false",
                 "--adapter.init_args.r", "2")
    baseline = instantiate(args)
    with caplog.at_level(logging.WARNING, logger="gaft.pipelines.supervised"):
        summary = baseline.run()
    assert baseline.trained_pairs == [(0, 0), (0, 1)]  # one training per direction, on repetition 0
    assert sorted(p.name for p in (out / "models").iterdir()) == ["rep000_dir0", "rep000_dir1"]
    assert LEAKAGE_CAVEAT in summary["notes"] and "test normals of later repetitions were seen in training" in \
        LEAKAGE_CAVEAT
    assert any(LEAKAGE_CAVEAT in r.getMessage() for r in caplog.records)
    assert summary["retrain_every_repetition"] is False and summary["repetitions_done"] == 2
    # the split the adapter saw is repetition 0's; repetition 1 tests on another normal part with it
    split0 = LosoSplitter(baseline.frames(), seed=0, folds=3).split(0, 0)
    record = json.loads((out / "models" / "rep000_dir0" / "adapter.json").read_text())["training"]
    assert record["split_id"] == split0.split_id and record["repetition"] == 0

    # a rerun trains nothing; losing one result re-evaluates it with the saved adapter
    results = out / "results.csv"
    before = results.read_text()
    weights = load_file(out / "models" / "rep000_dir1" / "adapter.safetensors")
    lines = before.splitlines()
    results.write_text("\n".join(lines[:-1]) + "\n")
    again = instantiate(args)
    again.run()
    assert again.trained_pairs == [] and results.read_text() == before
    assert all(torch.equal(v, load_file(out / "models" / "rep000_dir1" / "adapter.safetensors")[k])
               for k, v in weights.items())

    # other training settings in the same folder: refused before anything is trained
    with pytest.raises(ProtocolError, match="method_settings"):
        instantiate([*args, "--training.lr", "0.01"]).run()


def test_bad_configs_fail_with_the_key(shortcut_root, tmp_path):
    with pytest.raises(ValueError, match=r"trainer: unknown Lightning Trainer argument\(s\) \['max_epoch'\]"):
        instantiate(_args("sup_lora_qkv.yaml", shortcut_root, tmp_path, "--trainer", '{"max_epoch": 1}'))
    with pytest.raises(ValueError, match="trainer.devices must be 1"):
        instantiate(_args("sup_lora_qkv.yaml", shortcut_root, tmp_path, "--trainer.devices", "2"))
    with pytest.raises(ValueError, match="data.size 224 differs from backbone.img_size 42"):
        instantiate(_args("sup_lora_qkv.yaml", shortcut_root, tmp_path, "--data.size", "224"))
    assert isinstance(instantiate(_args("sup_lora_qkv.yaml", shortcut_root, tmp_path)), SupervisedBaseline)
