"""``gaft study``: planning, file-based state, and a tiny study interrupted, resumed and finished."""

import csv
import json
from pathlib import Path

import pytest
import yaml
from synth_fixtures import tiny_dataset

from gaft.cli import main
from gaft.pipelines.study import (
    DONE,
    PARTIAL,
    TODO,
    StudyError,
    load_study,
    parse_study,
    plan_study,
    read_log,
    run_study,
    step_state,
    step_to_run,
)

REPO = Path(__file__).resolve().parents[2]
SIZE = 42  # 3x3 patches: the pipeline runs whole in seconds


def _raw(out: Path, root: Path) -> dict:
    """A study of two methods on the tiny set: the frozen backbone and GAFT QKV (one seed, a few Stage 1 steps)."""
    return {
        "name": "tiny",
        "out": str(out),
        "data": {"traversal": str(root / "traversal"), "hazard": str(root / "hazard")},
        "backbone": {"name": "tiny", "weights": None},
        "seeds": [0],
        "protocol": {"repetitions": 2, "seed": 0, "folds": 3},
        "report": {"reference": "gaft_qkv", "draws": 200},
        "overrides": {
            "stage1": {"data": {"num_workers": 0, "batch_size": 2, "val_frac": 0.34, "size": SIZE},
                       "model": {"backbone": {"img_size": SIZE}, "preview_every_n_steps": 0},
                       "trainer": {"max_epochs": 1, "limit_train_batches": 2}},
            "probe": {"data": {"num_workers": 0, "size": SIZE, "variants": 2},
                      "model": {"backbone": {"img_size": SIZE},
                                "protocol": {"chunk": 2, "probe": {"steps": 50}, "tensorboard": False,
                                             "progress": False}},
                      "trainer": {"accelerator": "cpu"}},
        },
        "methods": [
            {"name": "frozen_rollout", "kind": "frozen", "probe": str(REPO / "configs/probe/frozen_rollout.yaml")},
            {"name": "gaft_qkv", "kind": "gaft", "probe": str(REPO / "configs/probe/gaft.yaml"),
             "stage1": [str(REPO / "configs/gaft/demo.yaml"), str(REPO / "configs/gaft/demo_qkv.yaml")]},
        ],
    }  # fmt: skip


def _statuses(outcome) -> dict[str, str]:
    return {r.step: r.status for r in outcome.records}


# the study file -----------------------------------------------------------------------------------


def test_study_files_of_the_repository_parse_and_plan():
    demo = load_study(REPO / "configs/study/demo.yaml")
    assert demo.seeds == (0, 1, 2) and demo.repetitions == 10 and demo.backbone_name == "compact_xs14"
    assert demo.backbone_weights == "runs/pretrain/demo/backbone.safetensors"  # the stand-in of gaft pretrain
    assert [m.name for m in demo.methods] == ["frozen_rollout", "frozen_mean", "frozen_cls", "sup_lora_qkv",
                                              "gaft_qkv", "gaft_qkv_mlp"]
    steps = plan_study(demo)
    # three frozen poolings once; per seed: one supervised step, two GAFT entries of two steps each
    assert len(steps) == 3 + 3 * (1 + 2 + 2)
    supervised = next(s for s in steps if s.id == "sup_lora_qkv/run2")
    assert (supervised.command, supervised.configs) == ("supervised", ("configs/baselines/demo_sup_lora_qkv.yaml",))
    # the entry's overrides over the study's: the supervised step gets both, and the study's protocol
    assert supervised.values["retrain_every_repetition"] is False and supervised.values["trainer"]["max_epochs"] == 1
    assert supervised.values["protocol"] == {"repetitions": 10, "seed": 0, "folds": 5, "tensorboard": False}
    assert supervised.values["seed"] == 2 and supervised.values["backbone"] == {
        "name": "compact_xs14", "weights": "runs/pretrain/demo/backbone.safetensors", "img_size": 112}
    paper = load_study(REPO / "configs/study/paper.yaml", {"data.hazard": "H", "backbone.weights": "W.pth"})
    assert paper.seeds == tuple(range(10)) and paper.repetitions == 50
    names = {m.name for m in paper.methods}
    assert names == {"frozen_rollout", "sup_lora_qkv", "sup_lora_qkv_mlp", "vpt_deep", "adaptformer", "gaft_qkv",
                     "gaft_qkv_mlp"}
    probe = next(s for s in plan_study(paper) if s.id == "gaft_qkv/run3/loso")
    assert (probe.command, probe.configs) == ("test", ("configs/probe/gaft.yaml",))
    assert probe.values["model"]["backbone"] == {"name": "dinov2_vits14", "weights": "W.pth"}
    assert probe.values["data"] == {"root": "H"} and probe.values["model"]["run"] == 3
    ablations = load_study(REPO / "configs/study/ablations.yaml")
    labels = {(m.name, m.group, m.setting) for m in ablations.methods}
    assert ("gaft_qkv", "beta_kl", "0.001") in labels and ("gaft_qkv", "rank", "8") in labels
    # pooling controls need no group: the report files frozen_cls / frozen_mean under Table 3's pooling rows
    assert ("frozen_cls", None, None) in labels and ablations.seeds == tuple(range(5))


def test_plan_paths_and_commands(tmp_path):
    study = parse_study(_raw(tmp_path / "s", tmp_path / "data"), "t.yaml", {"seeds": "0,4"})
    steps = plan_study(study)
    assert [s.id for s in steps] == ["frozen_rollout/loso", "gaft_qkv/run0/stage1", "gaft_qkv/run0/loso",
                                     "gaft_qkv/run4/stage1", "gaft_qkv/run4/loso"]
    fit, probe = steps[3], steps[4]
    assert fit.out == tmp_path / "s" / "gaft_qkv" / "run4" / "stage1"
    assert probe.adapter == fit.adapter == fit.out / "checkpoints" / "best.adapter.safetensors"
    assert (fit.command, fit.configs) == ("fit", tuple(_raw(tmp_path, tmp_path)["methods"][1]["stage1"]))
    assert fit.values["seed_everything"] == 4
    assert fit.values["trainer"]["logger"]["init_args"] == {"save_dir": str(tmp_path / "s" / "gaft_qkv"),
                                                            "name": "run4", "version": "stage1"}
    # the study's own values and its overrides merge key by key
    assert fit.values["data"] == {"root": str(tmp_path / "data" / "traversal"), "num_workers": 0, "batch_size": 2,
                                  "val_frac": 0.34, "size": SIZE}
    assert fit.values["trainer"]["max_epochs"] == 1 and fit.values["model"]["backbone"] == {"name": "tiny",
                                                                                          "img_size": SIZE}
    model = probe.values["model"]
    assert model["adapter"] == str(fit.adapter) and model["method"] == "gaft_qkv" and model["run"] == 4
    assert model["protocol"] == {"repetitions": 2, "seed": 0, "folds": 3, "chunk": 2, "probe": {"steps": 50},
                                 "tensorboard": False, "progress": False}
    assert model["out_dir"] == str(probe.out) and model["cache_dir"] == str(tmp_path / "s" / "cache" / "features")
    assert "run" not in steps[0].values["model"]  # the frozen backbone has no runs
    # what the child runs: the config files in order, then the values as one more config
    assert probe.argv() == ["--config", probe.configs[0], "--config", json.dumps(probe.values)]
    assert fit.argv()[:4] == ["--config", fit.configs[0], "--config", fit.configs[1]]

    # state follows the files: a last.ckpt makes the fit resumable, done.json + adapter make it done
    assert step_state(fit) == TODO and "ckpt_path" not in step_to_run(fit).values
    (fit.out / "checkpoints").mkdir(parents=True)
    (fit.out / "checkpoints" / "last.ckpt").write_bytes(b"x")
    assert step_state(fit) == PARTIAL
    assert step_to_run(fit).values["ckpt_path"] == "last"  # found by the Trainer in the fixed logger folder
    assert "ckpt_path" not in fit.values  # the plan itself stays as it was
    fit.adapter.write_bytes(b"x")
    assert step_state(fit) == PARTIAL  # a best adapter appears after the first epoch: not the end of the fit
    (fit.out / "done.json").write_text("{}")
    assert step_state(fit) == DONE
    probe.out.mkdir(parents=True)
    (probe.out / "results.csv").write_text("repetition\n")
    assert step_state(probe) == PARTIAL
    (probe.out / "summary.json").write_text(json.dumps({"repetitions_done": 1, "protocol": {"repetitions": 2}}))
    assert step_state(probe) == PARTIAL
    (probe.out / "summary.json").write_text(json.dumps({"repetitions_done": 2, "protocol": {"repetitions": 2}}))
    assert step_state(probe) == DONE


def test_ablation_entries_and_reuse_of_stage1(tmp_path):
    raw = _raw(tmp_path / "s", tmp_path / "data")
    gaft = raw["methods"][1]
    raw["methods"] = [
        {**gaft, "group": "beta_kl", "setting": 0.05},
        {"name": "gaft_qkv", "kind": "gaft", "probe": gaft["probe"], "group": "rank", "setting": 32,
         "stage1_of": "gaft_qkv-beta_kl-0.05"},
    ]
    study = parse_study(raw, "t.yaml")
    assert [m.id for m in study.methods] == ["gaft_qkv-beta_kl-0.05", "gaft_qkv-rank-32"]
    steps = plan_study(study)
    assert [s.id for s in steps] == ["gaft_qkv-beta_kl-0.05/run0/stage1", "gaft_qkv-beta_kl-0.05/run0/loso",
                                     "gaft_qkv-rank-32/run0/loso"]
    assert steps[2].adapter == steps[0].adapter  # rank 32 at β 0.05 is the same model: one Stage 1
    model = steps[2].values["model"]
    assert (model["group"], model["setting"]) == ("rank", "32")
    plain = plan_study(parse_study(_raw(tmp_path, tmp_path), "t.yaml"))[2]
    assert "group" not in plain.values["model"]  # Table 1 entries carry no ablation label


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda r: r.update(colour="red"), "t.yaml: Option 'colour' is not accepted"),
        (lambda r: r["methods"][0].pop("probe"), "a frozen entry needs 'probe'"),
        (lambda r: r["methods"][0].update(kind="magic"),
         "methods[0].kind: Expected a typing.Literal['frozen', 'gaft', 'supervised']"),
        (lambda r: r["methods"][1].update(config="x.yaml"), "'config' does not apply to a gaft entry"),
        (lambda r: r["methods"].append(dict(r["methods"][0])), "frozen_rollout appear twice"),
        (lambda r: r.update(seeds=[1, 1]), "seeds must be distinct"),
        (lambda r: r["protocol"].update(repetitions=0), "protocol.repetitions: expected an integer >= 1"),
        (lambda r: r["methods"][1].update(group="rank"), "'group' and 'setting' go together"),
        (lambda r: r["methods"][1].update(stage1_of="frozen_rollout"), "needs either 'stage1'"),
        (lambda r: r["data"].pop("traversal"), "data.traversal"),
        (lambda r: r["protocol"].update(colour=1), "protocol: unknown protocol key(s) ['colour']"),
        (lambda r: r["protocol"].update(beta=-1.0), "protocol.beta must be a positive number"),
        (lambda r: r["overrides"].update(fit={}), "overrides: Unexpected keys: {'fit'}"),
        (lambda r: r["methods"][1].update(stage1_overrides=["--trainer.max_epochs", 1]),
         "methods[1].stage1_overrides: Expected a <class 'dict'>, got list"),
        # the command-line lists of earlier study files; an empty mapping is refused too
        (lambda r: r.update(args={}), "t.yaml: Option 'args' is not accepted"),
    ],
)
def test_bad_study_files_name_the_key(tmp_path, change, message):
    raw = _raw(tmp_path, tmp_path)
    change(raw)
    with pytest.raises(StudyError, match="t.yaml") as err:
        plan_study(parse_study(raw, "t.yaml"))
    assert message in str(err.value)


def test_missing_config_file_is_refused_before_anything_runs(tmp_path):
    raw = _raw(tmp_path / "s", tmp_path)
    raw["methods"][0]["probe"] = "configs/probe/nothing.yaml"
    with pytest.raises(StudyError, match=r"methods\[0\].probe: configs/probe/nothing.yaml"):
        run_study(parse_study(raw, "t.yaml"), runner=lambda step, log: pytest.fail("ran a step"))
    assert not (tmp_path / "s").exists()


def test_overrides_take_dotted_keys_and_the_entry_wins(tmp_path):
    raw = _raw(tmp_path / "s", tmp_path)
    raw["overrides"]["probe"]["trainer.max_epochs"] = 3
    raw["methods"][1]["probe_overrides"] = {"model.protocol.chunk": 1, "data": {"variants": 4}}
    frozen, _, probe = plan_study(parse_study(raw, "t.yaml"))[:3]
    assert frozen.values["trainer"] == {"default_root_dir": str(frozen.out), "accelerator": "cpu", "max_epochs": 3}
    assert frozen.values["model"]["protocol"]["chunk"] == 2 and frozen.values["data"]["variants"] == 2
    assert probe.values["model"]["protocol"]["chunk"] == 1 and probe.values["data"]["variants"] == 4
    assert probe.values["model"]["protocol"]["probe"] == {"steps": 50}  # the rest of the study's protocol stays


def test_overrides_of_load_study_merge_key_by_key_over_the_file():
    # nested overrides keep the file's other keys (a flag into a mapping would replace the entry it names)
    demo = load_study(REPO / "configs/study/demo.yaml", {"overrides": {"stage1": {"trainer": {"max_epochs": 1}}},
                                                         "protocol.repetitions": 3, "report": {"draws": 50}})
    assert demo.overrides["stage1"]["trainer"] == {"accelerator": "cpu", "max_epochs": 1}
    assert demo.overrides["stage1"]["data"] == {"num_workers": 2, "size": 112}
    assert (demo.repetitions, demo.protocol["folds"], demo.report.draws, demo.report.seed) == (3, 5, 50, 0)
    with pytest.raises(StudyError, match=r"demo.yaml: report.draws: .*PositiveInt"):
        load_study(REPO / "configs/study/demo.yaml", {"report.draws": 0})
    with pytest.raises(StudyError, match=r"demo.yaml: methods\[2\]: Option 'colour' is not accepted"):
        raw = yaml.safe_load((REPO / "configs/study/demo.yaml").read_text())
        raw["methods"][2]["colour"] = {}  # an empty mapping under an unknown key is refused too
        parse_study(raw, str(REPO / "configs/study/demo.yaml"))


def test_command_line_reads_the_study_file_and_overrides_it(tmp_path, capsys):
    file = tmp_path / "t.yaml"
    file.write_text(yaml.safe_dump(_raw(tmp_path / "s", tmp_path)))
    assert main(["study", "--config", str(file), "--dry_run", "--data.hazard", "H", "--protocol.repetitions", "3",
                 "--only", "gaft_qkv", "--protocol.folds", "4"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [line.split() for line in lines[::3]] == [["todo", "gaft_qkv/run0/stage1"], ["todo", "gaft_qkv/run0/loso"]]
    assert lines[4].split() == ["gaft", "test", "--config", str(REPO / "configs/probe/gaft.yaml")]
    values = json.loads(lines[5].split("values: ", 1)[1])
    assert values["data"]["root"] == "H"
    assert values["model"]["protocol"] == {"repetitions": 3, "seed": 0, "folds": 4, "chunk": 2, "probe": {"steps": 50},
                                           "tensorboard": False, "progress": False}
    assert not (tmp_path / "s").exists()  # a dry run writes nothing

    raw = _raw(tmp_path / "s", tmp_path)
    raw["methods"][0]["colour"] = "red"
    file.write_text(yaml.safe_dump(raw))
    assert main(["study", "--config", str(file), "--dry_run"]) == 2
    assert f"gaft study: {file}: methods[0]: Option 'colour' is not accepted" in capsys.readouterr().err


# a tiny study end to end --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory):
    return tiny_dataset(tmp_path_factory)


def test_interrupted_study_resumes_without_redoing_finished_steps(tmp_path, tiny_root):
    out = tmp_path / "study"
    file = tmp_path / "tiny_study.yaml"
    raw = _raw(out, tiny_root)
    # a Table 3 row evaluating the same adapters under an ablation label: no Stage 1 of its own
    raw["methods"].append({"name": "gaft_qkv", "kind": "gaft", "probe": str(REPO / "configs/probe/gaft.yaml"),
                           "group": "prior", "setting": "proximity", "stage1_of": "gaft_qkv"})
    file.write_text(yaml.safe_dump(raw))
    study = load_study(file)
    frozen, fit, probe, relabelled = plan_study(study)

    # first call stops after one step, as an interruption would
    first = run_study(study, max_steps=1)
    assert _statuses(first) == {"frozen_rollout/loso": "ran", "gaft_qkv/run0/stage1": "not run",
                                "gaft_qkv/run0/loso": "not run", "gaft_qkv-prior-proximity/run0/loso": "not run"}
    assert not first.complete and first.report is None and step_state(frozen) == DONE

    # the second runs Stage 1; then the study is "killed" before recording the fit's end
    second = run_study(study, max_steps=1)
    assert _statuses(second)["frozen_rollout/loso"] == "skipped" and _statuses(second)["gaft_qkv/run0/stage1"] == "ran"
    adapter_mtime = fit.adapter.stat().st_mtime_ns
    (fit.out / "done.json").unlink()
    assert step_state(fit) == PARTIAL
    # ... and the frozen evaluation lost its last repetition and its summary
    results = frozen.out / "results.csv"
    rows = list(csv.DictReader(results.open()))
    kept = [r for r in rows if r["repetition"] == "0"]
    with results.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(kept)
    (frozen.out / "summary.json").unlink()
    assert step_state(frozen) == PARTIAL

    # the rerun (through the command line) resumes both and finishes with the report
    assert main(["study", "--config", str(file)]) == 0
    assert step_state(fit) == step_state(probe) == step_state(frozen) == step_state(relabelled) == DONE
    assert fit.adapter.stat().st_mtime_ns == adapter_mtime  # the finished fit was not trained again
    resumed = list(csv.DictReader(results.open()))
    assert resumed[: len(kept)] == kept and len(resumed) == len(rows)
    assert [r["f2"] for r in resumed] == [r["f2"] for r in rows]  # same splits, same probes, same scores
    log = read_log(out)
    assert [r["step"] for r in log if r["status"] == "ran"] == ["frozen_rollout/loso", "gaft_qkv/run0/stage1",
                                                                "gaft_qkv/run0/loso",
                                                                "gaft_qkv-prior-proximity/run0/loso"]
    assert [r["step"] for r in log if r["status"] == "resumed"] == ["frozen_rollout/loso", "gaft_qkv/run0/stage1"]
    report = json.loads((out / "report" / "report.json").read_text())
    assert {r["method"] for r in report["table1"] if r["kind"] == "method"} == {"frozen_rollout", "gaft_qkv"}
    assert (out / "report" / "figure2.png").stat().st_size > 10_000
    row = next(r for r in report["table3"] if r.get("group") == "prior")
    assert (row["method"], row["setting"], row["n_runs"]) == ("gaft_qkv", "proximity", 1)
    same = json.loads((relabelled.out / "summary.json").read_text())
    assert same["feature_cache"]["hit"] and same["metrics"] == json.loads((probe.out / "summary.json").read_text())[
        "metrics"]  # the same adapter: its features came from the cache and score alike
    assert [p["b"] for p in report["paired"]] == ["frozen_rollout"]

    # a finished study runs nothing, not even the report
    report_mtime = (out / "report" / "report.json").stat().st_mtime_ns
    again = run_study(study, runner=lambda step, log: pytest.fail(f"reran {step.id}"))
    assert set(_statuses(again).values()) == {"skipped"} and again.complete
    assert (out / "report" / "report.json").stat().st_mtime_ns == report_mtime

    # the folder is bound to its protocol: a rerun with other settings is refused
    with pytest.raises(StudyError, match="protocol.repetitions: recorded 2, requested 3"):
        run_study(load_study(file, {"protocol.repetitions": 3}))


def test_demo_refuses_to_run_outside_the_repository(tmp_path, monkeypatch, capsys):
    from gaft import demo

    monkeypatch.chdir(tmp_path)
    assert demo.main([]) == 2
    assert "run the demo from the repository root" in capsys.readouterr().err
