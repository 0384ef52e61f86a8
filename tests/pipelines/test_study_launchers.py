"""Launchers of ``gaft study``: steps at once (``--parallel``), submitit jobs (local executor, and SLURM with
stand-in ``sbatch``/``sacct``), ``--status``; the same files whichever launcher ran the steps."""

from __future__ import annotations

import json
import os
import shutil
import stat
import sys
from pathlib import Path

import pytest
import yaml
from synth_fixtures import tiny_dataset
from test_golden import REPO, golden_study

from gaft.cli import main
from gaft.pipelines.study import (
    DONE,
    Pin,
    StepRecord,
    StudyError,
    StudyRun,
    parse_study,
    plan_study,
    read_log,
    step_state,
)
from gaft.pipelines.study.launch.local import local_pins, schedule, visible_devices
from gaft.pipelines.study.launch.slurm import executor_parameters
from gaft.reproducibility import compare_trees

pytestmark = pytest.mark.usefixtures("plain_argv")
# what a launcher must leave equal under the reproducibility contract (within its tolerance: another launcher
# gives a step another thread count, and float sums change with it)
COMPARED = ("frozen_rollout/loso/results.csv", "gaft_qkv/run0/loso/results.csv",
            "gaft_qkv/run0/stage1/checkpoints/best.adapter.safetensors",
            "gaft_qkv/run0/stage1/checkpoints/last.adapter.safetensors")


def _tiny(out: Path, root: Path, **changes) -> dict:
    """The golden study's frozen and GAFT QKV entries: three steps, the probe after its fit."""
    raw = golden_study(out, root)
    raw["methods"] = [m for m in raw["methods"] if m["name"] in ("frozen_rollout", "gaft_qkv")]
    return {**raw, **changes}


def _write(path: Path, raw: dict) -> Path:
    path.write_text(yaml.safe_dump(raw))
    return path


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return tiny_dataset(tmp_path_factory)


@pytest.fixture(scope="module")
def sequential(golden_run):
    """The golden study, run one step after another (the default launcher): the reference files. Its
    frozen and GAFT QKV steps are those of :func:`_tiny` (the same configs and seeds)."""
    return golden_run


def _same_files(a: Path, b: Path) -> None:
    found = compare_trees(a, b, COMPARED)
    print(f"launcher vs sequential: {found.summary()}")
    assert found.ok, "\n".join(found.differences)


# plan, settings, slots: no step runs ---------------------------------------------------------------


def test_probes_depend_on_the_fit_of_their_adapter(tmp_path):
    raw = golden_study(tmp_path / "s", tmp_path)
    raw["methods"].append({"name": "gaft_qkv", "kind": "gaft", "probe": str(REPO / "configs/probe/gaft.yaml"),
                           "group": "prior", "setting": "proximity", "stage1_of": "gaft_qkv"})
    after = {s.id: s.after for s in plan_study(parse_study(raw, "t.yaml"))}
    assert after == {"frozen_rollout/loso": (), "sup_lora_qkv/run0": (), "gaft_qkv/run0/stage1": (),
                     "gaft_qkv/run0/loso": ("gaft_qkv/run0/stage1",), "gaft_qkv_mlp/run0/stage1": (),
                     "gaft_qkv_mlp/run0/loso": ("gaft_qkv_mlp/run0/stage1",),
                     "gaft_qkv-prior-proximity/run0/loso": ("gaft_qkv/run0/stage1",)}


def test_slurm_section_per_step_kind_and_its_errors(tmp_path):
    raw = _tiny(tmp_path, tmp_path, slurm={"partition": "gpu", "mem_gb": 16, "stage1": {"timeout_min": 720},
                                           "probe.gpus_per_node": 0, "cluster": "local"})
    study = parse_study(raw, "t.yaml", {"slurm.partition": "big"})  # the command line wins
    assert study.cluster == "local"
    assert study.resources("stage1") == {"timeout_min": 720, "gpus_per_node": 1, "partition": "big", "mem_gb": 16}
    assert study.resources("probe") == {"timeout_min": 240, "gpus_per_node": 0, "partition": "big", "mem_gb": 16}
    assert study.fixed() == parse_study(_tiny(tmp_path, tmp_path), "t.yaml").fixed()  # resources bind no folder
    for slurm, message in [({"gpus": 1}, "slurm: unknown key(s) gpus"),
                           ({"stage1": {"timeout_min": "1h"}}, "slurm.stage1.timeout_min: expected an integer >= 1"),
                           ({"mem_gb": True}, "slurm.mem_gb: expected a number >= 1"),
                           ({"setup": "module load cuda"}, "slurm.setup: expected a list of shell lines"),
                           ({"cluster": "pbs"}, "slurm.cluster: expected one of slurm, local")]:
        with pytest.raises(StudyError, match="t.yaml") as err:
            parse_study(_tiny(tmp_path, tmp_path, slurm=slurm), "t.yaml")
        assert message in str(err.value)
    # what submitit gets: its generic names, SLURM's prefixed, the dependency as sbatch options
    assert executor_parameters({"timeout_min": 60, "partition": "gpu", "additional_parameters": {"mail-type": "END"}},
                               "gaft-x-probe", after=["7_0", "8"]) == {
        "name": "gaft-x-probe", "timeout_min": 60, "slurm_partition": "gpu",
        "slurm_additional_parameters": {"dependency": "afterok:7_0:8", "kill-on-invalid-dep": "yes",
                                        "mail-type": "END"}}


def test_slots_share_gpus_round_robin_and_cpu_threads_evenly(monkeypatch):
    assert local_pins(3, devices=["0", "1"], cpus=8) == [Pin("0", 2), Pin("1", 2), Pin("0", 2)]
    assert local_pins(2, devices=[], cpus=2) == [Pin(None, 1), Pin(None, 1)]
    assert local_pins(4, devices=[], cpus=2) == [Pin(None, 1)] * 4  # never below one thread
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "2,3")
    assert visible_devices() == ["2", "3"]
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "1,-1,0")  # CUDA stops at the first invalid entry
    assert visible_devices() == ["1"]
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "")
    assert visible_devices() == []


def _pinned_child(out: str) -> None:
    import torch

    from gaft.pipelines.study.child import apply_pin

    apply_pin(Pin("3", 1))
    Path(out).write_text(json.dumps({"cuda": os.environ["CUDA_VISIBLE_DEVICES"], "omp": os.environ["OMP_NUM_THREADS"],
                                     "threads": torch.get_num_threads()}))


def test_a_fork_server_child_is_pinned_after_torch_was_imported(tmp_path):
    from gaft.pipelines.study.child import child_context

    process = child_context().Process(target=_pinned_child, args=(str(tmp_path / "pin.json"),))
    process.start()
    process.join()
    assert process.exitcode == 0
    assert json.loads((tmp_path / "pin.json").read_text()) == {"cuda": "3", "omp": "1", "threads": 1}


def test_schedule_holds_back_only_what_depends_on_a_failed_step(tmp_path):
    from rich.console import Console

    study = parse_study(golden_study(tmp_path / "s", tmp_path), "t.yaml")
    (tmp_path / "s").mkdir()
    steps = plan_study(study)
    run = StudyRun(study, steps, [step_state(s) for s in steps], Console(file=open(os.devnull, "w")))  # noqa: SIM115
    started, at_once, running = [], [], set()

    def start(item):
        started.append(item.step.id)
        running.add(item.step.id)
        at_once.append(len(running))
        return item.step.id

    def wait(items):
        done = items[0]  # the oldest ends first
        running.discard(done.step.id)
        return [done]

    def settle(item, seconds):
        if item.step.id == "gaft_qkv/run0/stage1":
            return 1, None
        if item.step.kind == "stage1":  # the probe checks that its adapter exists
            item.step.adapter.parent.mkdir(parents=True)
            item.step.adapter.write_bytes(b"x")
        return 0, None

    failed = schedule(run, [Pin(), Pin()], start, wait, settle, stop=lambda items: None)
    assert failed.step == "gaft_qkv/run0/stage1"
    # plan order, two at once, each probe after its own fit; the failed fit's probe never starts
    assert started == ["frozen_rollout/loso", "sup_lora_qkv/run0", "gaft_qkv/run0/stage1",
                       "gaft_qkv_mlp/run0/stage1", "gaft_qkv_mlp/run0/loso"]
    assert max(at_once) == 2
    assert {r.step: r.status for r in run.records}["gaft_qkv/run0/loso"] == "not run"
    assert [r["step"] for r in read_log(study.out) if r["status"] == "failed"] == ["gaft_qkv/run0/stage1"]
    assert isinstance(run.records[0], StepRecord)


# the tiny study, run -----------------------------------------------------------------------------


@pytest.mark.e2e
def test_parallel_two_gives_the_sequential_files(root, sequential, tmp_path):
    out = tmp_path / "study"
    file = _write(tmp_path / "tiny.yaml", _tiny(out, root))
    assert main(["study", "--config", str(file), "--parallel", "2", "--no_report"]) == 0
    _same_files(out, sequential)
    log = read_log(out)
    ran = [r["step"] for r in log if r["status"] == "ran"]
    assert sorted(ran) == sorted(["frozen_rollout/loso", "gaft_qkv/run0/stage1", "gaft_qkv/run0/loso"])
    assert ran.index("gaft_qkv/run0/stage1") < ran.index("gaft_qkv/run0/loso")


@pytest.mark.e2e
def test_submitit_local_executor_keeps_the_order_and_resubmits_only_the_failed_step(root, sequential, tmp_path,
                                                                                    capsys):
    pytest.importorskip("submitit", reason="the optional extra 'cluster' (submitit) is not installed")
    probe = tmp_path / "frozen_rollout.yaml"
    good = (REPO / "configs/probe/frozen_rollout.yaml").read_text()
    probe.write_text(good + "\nno_such_option: 1\n")  # the frozen evaluation fails at its config
    out = tmp_path / "study"
    raw = _tiny(out, root)
    raw["methods"][0]["probe"] = str(probe)
    file = _write(tmp_path / "tiny.yaml", raw)
    command = ["study", "--config", str(file), "--launcher", "submitit", "--slurm.cluster", "local",
               "--parallel", "2", "--no_report"]
    assert main(command) == 1
    frozen, fit, evaluation = plan_study(parse_study(raw, "tiny.yaml"))
    assert step_state(fit) == step_state(evaluation) == DONE and step_state(frozen) != DONE
    log = read_log(out)
    submitted = [(r["step"], r["job_id"]) for r in log if r["status"] == "submitted"]
    assert [s for s, _ in submitted] == ["frozen_rollout/loso", "gaft_qkv/run0/stage1", "gaft_qkv/run0/loso"]
    assert len({j for _, j in submitted}) == 3 and all(r["cluster"] == "local" for r in log if "cluster" in r)
    # the local executor has no dependencies: the probe was submitted after its fit's job recorded its end
    lines = [(r["step"], r["status"]) for r in log]
    assert lines.index(("gaft_qkv/run0/stage1", "ran")) < lines.index(("gaft_qkv/run0/loso", "submitted"))
    job_dirs = {j: out / "slurm" / j for _, j in submitted}
    assert all((d / f"{j}_0_result.pkl").is_file() for j, d in job_dirs.items())
    capsys.readouterr()

    assert main(["study", "--config", str(file), "--status"]) == 0
    status = capsys.readouterr().out.splitlines()
    assert status[0].startswith("study golden: 3 steps: 2 done, 1 failed")
    failed = next(line for line in status if "frozen_rollout/loso" in line).split()
    assert failed[0] == "failed" and failed[-1] == str(out / "logs" / "frozen_rollout_loso.log")
    assert "no_such_option" in (out / "logs" / "frozen_rollout_loso.log").read_text()

    probe.write_text(good)
    assert main(command) == 0
    again = read_log(out)[len(log):]
    assert [r["step"] for r in again if r["status"] == "submitted"] == ["frozen_rollout/loso"]
    assert {r["step"] for r in again if r["status"] == "skipped"} == {"gaft_qkv/run0/stage1", "gaft_qkv/run0/loso"}
    _same_files(out, sequential)
    capsys.readouterr()
    assert main(["study", "--config", str(file), "--status"]) == 0
    assert capsys.readouterr().out.splitlines()[0].startswith("study golden: 3 steps: 3 done")


# SLURM, with stand-in commands: what is submitted, and how a rerun treats queued and failed jobs ---------


_SBATCH = """
import os, shutil, sys
from pathlib import Path
here = Path(os.environ["FAKE_SLURM"])
number = int((here / "next").read_text()) if (here / "next").exists() else 1000
(here / "next").write_text(str(number + 1))
shutil.copyfile(sys.argv[-1], here / f"sbatch_{number}.sh")
if os.environ.get("FAKE_SLURM_OUTCOME"):  # the jobs "end" at once: submitit's result file beside each job log
    import cloudpickle
    lines = [line.strip()[10:] for line in open(sys.argv[-1]) if line.startswith("#SBATCH --")]
    flags = dict(line.split("=", 1) for line in lines if "=" in line)
    tasks = int(flags["array"].split("%")[0].split("-")[1]) + 1 if "array" in flags else 0
    for job in [f"{number}_{k}" for k in range(tasks)] or [str(number)]:
        main_id, _, index = job.partition("_")
        log = Path(flags["output"].replace("%j", job).replace("%A", main_id).replace("%a", index))
        log.parent.mkdir(parents=True, exist_ok=True)
        with open(log.parent / f"{job}_0_result.pkl", "wb") as handle:
            cloudpickle.dump((os.environ["FAKE_SLURM_OUTCOME"], "stand-in job"), handle)
print(f"Submitted batch job {number}")
"""
_SACCT = """
import json, os, sys
from pathlib import Path
states = json.loads((Path(os.environ["FAKE_SLURM"]) / "states.json").read_text() or "{}")
print("JobID|State|NodeList")
ids = [sys.argv[i + 1] for i, a in enumerate(sys.argv) if a == "-j"]
for main_id in ids:
    mine = {k: v for k, v in states.items() if k == main_id or k.startswith(main_id + "_")}
    for job, state in (mine or {main_id: "PENDING"}).items():
        print(f"{job}|{state}|node1")
"""


@pytest.fixture
def fake_slurm(tmp_path, monkeypatch):
    """``sbatch`` (records the script, answers with a job id), ``sacct`` (states from states.json), ``srun``."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    for name, code in (("sbatch", _SBATCH), ("sacct", _SACCT), ("srun", "")):
        path = bin_dir / name
        path.write_text(f"#!{sys.executable}\n{code}")
        path.chmod(path.stat().st_mode | stat.S_IEXEC)
    (tmp_path / "states.json").write_text("{}")
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")
    monkeypatch.setenv("FAKE_SLURM", str(tmp_path))
    return tmp_path


def _flags(script: Path) -> dict[str, str]:
    lines = [line.removeprefix("#SBATCH --") for line in script.read_text().splitlines() if line.startswith("#SBATCH")]
    return dict(line.split("=", 1) if "=" in line else (line, "") for line in lines)


def test_slurm_arrays_and_afterok_then_reruns_leave_queued_jobs_and_resubmit_failed_ones(tmp_path, fake_slurm,
                                                                                         capsys):
    submitit = pytest.importorskip("submitit", reason="the optional extra 'cluster' (submitit) is not installed")
    assert shutil.which("srun") and submitit.AutoExecutor.which() == "slurm"
    out = tmp_path / "study"
    raw = golden_study(out, tmp_path / "data")
    raw["slurm"] = {"partition": "gpu", "cpus_per_task": 8, "supervised": {"mem_gb": 32}}
    file = _write(tmp_path / "golden.yaml", raw)
    for kind in ("traversal", "hazard"):
        (tmp_path / "data" / kind).mkdir(parents=True)
    command = ["study", "--config", str(file), "--launcher", "submitit", "--slurm.stage1.timeout_min", "720"]
    assert main(command) == 0
    scripts = {int(p.stem.split("_")[1]): _flags(p) for p in fake_slurm.glob("sbatch_*.sh")}
    # the two fits: one array; the baseline: a job; each GAFT probe: a job after its fit; the frozen probe: a job
    assert sorted(scripts) == [1000, 1001, 1002, 1003, 1004]
    fits, baseline, qkv, mlp, frozen = (scripts[k] for k in sorted(scripts))
    assert fits["array"] == "0-1%2" and fits["time"] == "720" and fits["job-name"] == "gaft-golden-stage1"
    assert (fits["partition"], fits["cpus-per-task"], fits["gpus-per-node"]) == ("gpu", "8", "1")
    assert baseline["mem"] == "32GB" and baseline["time"] == "240" and "dependency" not in baseline
    assert (qkv["dependency"], mlp["dependency"]) == ("afterok:1000_0", "afterok:1000_1")
    assert qkv["kill-on-invalid-dep"] == "yes" and "dependency" not in frozen
    log = read_log(out)
    jobs = {r["step"]: r["job_id"] for r in log if r["status"] == "submitted"}
    assert jobs == {"gaft_qkv/run0/stage1": "1000_0", "gaft_qkv_mlp/run0/stage1": "1000_1",
                    "sup_lora_qkv/run0": "1001", "gaft_qkv/run0/loso": "1002", "gaft_qkv_mlp/run0/loso": "1003",
                    "frozen_rollout/loso": "1004"}
    # what a job runs: the step, through run_job, from its pickle
    submission = submitit.SlurmJob(folder=out / "slurm" / "%j", job_id="1001").submission()
    assert submission.function.__name__ == "run_job" and submission.args[0].id == "sup_lora_qkv/run0"
    capsys.readouterr()

    (fake_slurm / "states.json").write_text(json.dumps({"1000_0": "RUNNING", "1000_1": "PENDING", "1001": "FAILED"}))
    assert main(["study", "--config", str(file), "--status"]) == 0
    lines = {line.split()[1]: line.split() for line in capsys.readouterr().out.splitlines()[1:]}
    assert lines["gaft_qkv/run0/stage1"][:4] == ["running", "gaft_qkv/run0/stage1", "job", "1000_0"]
    assert lines["gaft_qkv/run0/loso"][0] == "queued" and "1000_0)" in lines["gaft_qkv/run0/loso"]
    assert lines["sup_lora_qkv/run0"][0] == "failed"

    # the rerun leaves the queued and running jobs alone and resubmits the failed baseline alone
    assert main(command) == 0
    assert sorted(int(p.stem.split("_")[1]) for p in fake_slurm.glob("sbatch_*.sh")) == [1000, 1001, 1002, 1003, 1004,
                                                                                         1005]
    again = [r for r in read_log(out)[len(log):] if r["status"] == "submitted"]
    assert [(r["step"], r["job_id"]) for r in again] == [("sup_lora_qkv/run0", "1005")]
    assert "job 1000_0 running, left alone" in capsys.readouterr().out


def test_slurm_wait_polls_until_the_jobs_ended_and_reports_the_failed(root, tmp_path, fake_slurm, monkeypatch, capsys):
    pytest.importorskip("submitit", reason="the optional extra 'cluster' (submitit) is not installed")
    monkeypatch.setenv("FAKE_SLURM_OUTCOME", "error")
    out = tmp_path / "study"
    file = _write(tmp_path / "tiny.yaml", _tiny(out, root))
    assert main(["study", "--config", str(file), "--launcher", "submitit", "--wait"]) == 1
    printed = capsys.readouterr().out
    assert "job 1001 submitted after job 1000" in printed and "study failed" in printed
    assert printed.count("failed (exit status 1)") == 3
